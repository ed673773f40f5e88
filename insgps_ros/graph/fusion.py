"""ROS-free logic of ``fusion_node``: the loosely coupled EKF and the closed loop.

Inputs (``on_*`` methods, plain data of :mod:`insgps_ros.graph.types`):
``/imu/data``, ``/gps/fix`` and, with ``ins.mode: external``, ``/ins/odom``.
With ``ins.mode: internal`` the fusion hosts an :class:`InsComponent` itself
and applies its corrections in-process. Every method returns a
:class:`~insgps_ros.graph.outputs.FusionOutput` with what to publish; nothing reads a clock.

Closed loop across two nodes (DESIGN.md section 5). At a GNSS epoch the fusion
takes the INS state of the first IMU sample at or after the fix stamp,
updates, and publishes the corrected state (``/ins/reset``) and the bias
estimates (``/ins/imu_bias``) stamped with that sample's time ``t_k``; the INS
replaces its state at ``t_k`` and re-integrates. Corrections are absolute, so
they are exact whatever the latency and a later one supersedes a lost one.

Until the INS has applied a correction (transport latency), the fusion carries
on from the corrected state itself: it integrates the same IMU samples from
``t_k`` (the "shadow" of what the INS will compute), and uses and publishes
that. So its output equals the in-process closed loop whatever the latency.
It knows the INS applied the correction because the INS integrates position
with the trapezoidal rule: two consecutive ``/ins/odom`` states satisfy
``r_j = r_i + (v_i + v_j) tau / 2`` exactly unless a correction came in
between. If no such jump has been seen by the next GNSS epoch, the correction
was lost: the difference between the INS's state and the shadow, and the bias
change, go back into the error state, and the next (absolute) correction
carries them. Latency must stay below the GNSS interval.
"""

from __future__ import annotations

import bisect
import functools
import math
import re
import statistics
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from itertools import pairwise, repeat

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.align import Aligner
from insgps_ros.graph.constraints import MotionConstraints
from insgps_ros.graph.frames import MapFrame, OdomFrame, bias_to_imu, nav_to_odom, odom_to_nav
from insgps_ros.graph.history import History, Rows
from insgps_ros.graph.inputs import FAR, INVALID, LOOP, OK, RANGE, RELEASE, ImuGate, Mounting, fix_problem
from insgps_ros.graph.ins import STAMP_TOLERANCE, InsComponent, StateBlock
from insgps_ros.graph.outputs import EpochRecord, FusedRun, FusedState, FusionCounters, FusionOutput, InsRun
from insgps_ros.graph.params import ParameterError, Value, check_value, imu_error_states, imu_noise
from insgps_ros.graph.plausibility import (
    Limits,
    Throttle,
    finite,
    odom_problem,
    pose_problem,
    velocity_problem,
)
from insgps_ros.graph.types import (
    COVARIANCE_TYPE_DIAGONAL_KNOWN,
    COVARIANCE_TYPE_UNKNOWN,
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    SERVICE_GPS,
    STATUS_FIX,
    DiagStatus,
    GnssFix,
    GnssVelocity,
    ImuSample,
    Odom,
    PoseStamped,
    SampleArrays,
    sample_arrays,
)
from insgps_ros.nav.chi2 import chi2_threshold
from insgps_ros.nav.earth import C_e_n, C_n_e, ecef_to_geodetic, geodetic_to_ecef
from insgps_ros.nav.ekf import ErrorStateEKF
from insgps_ros.nav.error_model import BA, BG, DR, DV, PSI, GnssErrorProcess, gyro_compensation
from insgps_ros.nav.imu_model import compensate
from insgps_ros.nav.loosely_coupled import FilterConfig, fuse_position, white_gnss_covariance_e
from insgps_ros.nav.measurements import velocity_measurement
from insgps_ros.nav.rotation import dcm_to_euler, dcm_to_rotvec, euler_to_dcm, quat_to_dcm
from insgps_ros.nav.strapdown import NavState, mechanise

#: Roll and pitch 1-sigma (at least) after a re-initialisation, deg.
REINIT_TILT_SIGMA = 2.0
#: While not aligned, the status line is logged again after this many seconds, s.
NOT_ALIGNED_REPORT = 10.0
#: A position jump between consecutive /ins/odom states larger than this means a correction, m.
JUMP_THRESHOLD = 1e-6
#: GNSS age beyond which the diagnostics report an outage, s.
OUTAGE_AFTER = 2.0
#: Fixes, velocities and /ins/odom states stamped more than this after the newest IMU sample are
#: refused, s (DDS may deliver a fix before the IMU samples up to its stamp, never seconds before).
AHEAD_LIMIT = 1.0


def _guarded(method: Callable[..., FusionOutput]) -> Callable[..., FusionOutput]:
    """An input method whose call may have found the state not finite: then the filter starts over."""

    @functools.wraps(method)
    def call(self: FusionComponent, *args: object, **kwargs: object) -> FusionOutput:
        out = method(self, *args, **kwargs)
        if self._poisoned:
            out.extend(self._reset_nonfinite())
        return out

    return call


@dataclass
class _Correction:
    """A correction sent to the INS node and not yet seen applied."""

    t: float  # stamp, s
    d_b_a: NDArray  # bias-estimate changes it made, m/s^2 and rad/s
    d_b_g: NDArray
    shadow: NavState  # the state the INS will have once it applies the correction
    sent: float = -math.inf  # stamp of the newest state when it was sent, s
    d_s_a: NDArray | float = 0.0  # scale-factor-estimate changes it made, fractions
    d_s_g: NDArray | float = 0.0


def filter_config(values: dict[str, Value], position_sigma: float) -> FilterConfig:
    """The filter configuration of a parameter set (see :mod:`insgps_ros.graph.params`)."""
    ch, cv = float(values["gnss.correlated_sigma_h"]), float(values["gnss.correlated_sigma_v"])
    process = GnssErrorProcess((ch, ch, cv), float(values["gnss.correlation_time"])) if ch or cv else None
    lever = [float(x) for x in values["gnss.lever_arm"]]  # type: ignore[union-attr]
    return FilterConfig(
        noise=imu_noise(values),
        lever_arm_b=(lever[0], lever[1], lever[2]),
        gnss_process=process,
        gate_probability=float(values["gnss.gate_probability"]),
        gnss_sigma_floor=float(values["gnss.sigma_floor"]),
        init_position_sigma=position_sigma,
        init_velocity_sigma=float(values["init.velocity_sigma"]),
        init_heading_sigma=math.radians(float(values["init.heading_sigma"])),
        init_tilt_sigma=math.radians(float(values["init.tilt_sigma"])),
        propagation_interval=float(values["filter.propagation_interval"]),
        error_states=imu_error_states(values),
    )


class FusionComponent:
    """Loosely coupled INS/GNSS fusion with closed-loop correction of an INS.

    Parameters
    ----------
    values : dict
        Validated parameters (:func:`insgps_ros.graph.params.load_params`).
    share_ins : bool
        The host takes ``/ins/odom`` from the INS this component hosts (offline
        with zero latency, where an external INS would compute the very same
        states): the INS logic of ``ins.mode: internal``, its states in
        :attr:`FusionOutput.ins`; ``ins.mode`` is still what diagnostics report.
    runs : bool
        The block path gives its outputs as :class:`FusedRun` and :class:`InsRun`
        items (arrays, no state object per output), for a host that encodes
        them a block at a time (the offline host).
    """

    def __init__(self, values: dict[str, Value], share_ins: bool = False, runs: bool = False) -> None:
        self.values = values
        self.loops = 0
        self.share_ins = share_ins
        self.runs = runs
        self.internal = values["ins.mode"] == "internal" or share_ins
        if values.get("filter.gyro_misalignment") and not self.internal:
            raise ParameterError("filter.gyro_misalignment needs ins.mode: internal (ins_node gets no M_g)")
        # In-process INS: it gets samples already in the body frame and screened.
        self.ins = InsComponent(float(values["ins.buffer_length"])) if self.internal else None
        self.counters = FusionCounters()
        self.config: FilterConfig | None = None
        self.ekf: ErrorStateEKF | None = None
        self.map: MapFrame | None = None
        self.nav: NavState | None = None  # last corrected INS state
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)
        #: Scale-factor estimates (fractions), None without the states (set at alignment).
        self.s_a: NDArray | None = None
        self.s_g: NDArray | None = None
        #: Gyro misalignment estimates (six, rad; ``filter.gyro_misalignment``) and the gyro
        #: compensation matrix ``(I + M_g)^-1`` they give, None without them.
        self.m_g: NDArray | None = None
        self._G_g: NDArray | None = None
        self._prev_ins: NavState | None = None  # last /ins/odom state as received (jump test)
        self._imu: History[ImuSample] = History()  # recent samples: levelling window and F
        self._early: deque[GnssFix] = deque()  # valid fixes stamped after the newest IMU sample
        self._early_ins: deque[Odom] = deque()  # /ins/odom states stamped after the newest IMU sample
        self._fixes: deque[GnssFix] = deque()  # valid fixes waiting for their INS state
        self._velocities: deque[GnssVelocity] = deque()  # waiting for their state and earlier fixes
        #: Called with an :class:`EpochRecord` at alignment and every accepted update (smoother).
        self.recorder: Callable[[EpochRecord], None] | None = None
        self._pending: _Correction | None = None
        self._ins_nav: NavState | None = None  # last state received on /ins/odom
        self._last_fix_t = -math.inf
        self._last_ins_t = -math.inf
        self._last_diag_t = -math.inf
        self._missing_reported = 0  # IMU samples found missing up to the last /diagnostics
        self._align_status = "waiting for IMU and a valid GNSS fix"
        self._last_logged = ""
        self._last_logged_t = -math.inf  # stamp of the last status logged while nothing is fused, s
        self._fixes_received = 0  # on the GNSS topic, valid or not
        self._fixes_valid = 0
        self._invalid_reason = ""
        self._default_sigma_logged = False
        self._dt = 0.01  # IMU interval, s (measured at alignment)
        self.limits = Limits.from_params(values)
        self.gate = ImuGate.from_params(values)
        #: Log lines of input refusals: one per cause per 10 s of the IMU stream (plausibility.Throttle).
        self._throttle = Throttle()
        #: Messages the host could not decode, per topic (``messages_undecodable`` on /diagnostics).
        self.undecodable: dict[str, int] = {}
        #: Publishers on the IMU topic, as the host last saw them (0: unknown), for the time-base warning.
        self.imu_publishers = 0
        self._poisoned = False  # the state or covariance was found not finite: nothing more is published
        self.mounting = Mounting.from_rpy_deg(values["imu.mounting_rpy"])  # type: ignore[arg-type]
        lever = np.asarray(values["gnss.lever_arm"], float)
        self.aligner = Aligner(values, self._fix_covariance, lever)
        self.constraints = MotionConstraints(values)
        self._navs: History[NavState] = History()  # recent corrected states, for late fixes
        self._rejected_since = math.inf  # first of the current run of gate rejections, s
        self._init_frames()
        self._run: deque[tuple[GnssFix, NDArray]] = deque()  # its fixes and their ENU covariances
        self._run_jumped = False  # the run began right after an accepted fix: the fixes jumped
        self._last_accepted_t = -math.inf  # stamp of the last fix the gate accepted, s
        self._last_innovation: tuple[NDArray, NDArray] | None = None  # its innovation and R, ECEF
        self._fix_interval = math.nan  # nominal fix interval, s (median of the recent ones)
        self._fix_stamps: deque[float] = deque(maxlen=11)
        self._last_stamp = -math.inf  # stamp of the newest valid fix taken, s
        self._frozen_run = 0  # frozen fixes in a row
        #: The last fix position and the stamp when it first came.
        self._repeat: tuple[tuple[float, float, float], float] | None = None
        self._output_interval = -math.inf  # output.rate: index of the last 1/rate interval published

    # ------------------------------------------------------------------ inputs

    @property
    def aligned(self) -> bool:
        """True once the filter has its initial state (nothing fused is published before)."""
        return self.ekf is not None

    @_guarded
    def on_imu(self, s: ImuSample) -> FusionOutput:
        """An ``/imu/data`` sample (IMU frame; rotated into the body frame here)."""
        return self._gated(s)

    def _gated(self, s: ImuSample) -> FusionOutput:
        """``s`` through the gate, then :meth:`_after_gate` (and the samples a confirmed jump releases)."""
        gate = self.gate
        gaps, far, other = gate.gaps, gate.counts[FAR], gate.other_samples
        verdict = gate.check(s)
        if verdict != RELEASE:
            out = self._after_gate(s, verdict, gaps)
        else:
            out = FusionOutput()
            for x, v, before in gate.take_released():
                if self.gate is gate:
                    out.extend(self._after_gate(x, v, before))
                else:  # restarted on a loop: the new gate judges the rest
                    out.extend(self._gated(x))
        if gate.counts[FAR] > far:
            out.log.extend(self._stamp_lines(gate, gate.other_samples > other))
        return out

    def _stamp_lines(self, gate: ImuGate, other_base: bool) -> list[tuple[int, str]]:
        """The (rate-limited) line about IMU stamps far from their neighbours, or in another time base."""
        topic = str(self.values["imu_topic"])
        t = gate.last_t
        if other_base:
            if not self._throttle.allow("time_base", t):
                return []
            n = self.imu_publishers
            publishers = f"{n} publishers" if n else "its publishers"
            return [(DIAG_WARN, (
                f"{topic}: stamps in two time bases ({publishers}): those {gate.other_base:+.3f} s from the "
                f"filter's are ignored ({gate.other_samples} samples so far)"
            ))]  # fmt: skip
        if not self._throttle.allow(FAR, t):
            return []
        return [(DIAG_WARN, f"{topic}: stamps far from their neighbours dropped ({gate.counts[FAR]} in all)")]

    @_guarded
    def on_imu_block(self, samples: Sequence[ImuSample], arrays: SampleArrays | None = None) -> FusionOutput:
        """Many ``/imu/data`` samples in arrival order: what :meth:`on_imu` of each gives, in one output.

        With the INS hosted (``ins.mode: internal`` or ``share_ins``), the
        filter aligned and no fix waiting for its state, the samples the gate
        passes plainly (rotated into the body frame as arrays, and as samples
        made on access) are integrated by the INS in
        one call (:meth:`InsComponent.step_block`; no correction can come
        between them) and then go through the filter one by one as in
        :meth:`on_imu`; any other sample is :meth:`on_imu`'s. ``arrays``: the
        samples as arrays (:func:`~insgps_ros.graph.ins.sample_arrays`), if the
        host has them.
        """
        out = FusionOutput()
        n, i = len(samples), 0
        body: tuple[Sequence[ImuSample], SampleArrays] | None = None  # the samples in the body frame
        while i < n:
            ins, gate = self.ins, self.gate
            if not (
                self.internal
                and ins is not None
                and ins.initialised
                and self.aligned
                and not self._early
                and not self._fixes
                and not self._velocities
            ):
                out.extend(self.on_imu(samples[i]))
                i += 1
                continue
            if arrays is None:
                arrays = sample_arrays(samples)
            if body is None:
                body = self.mounting.apply_block(samples, arrays)
            # A run ends with the sample that brings a constraint update (if one is due in it).
            due = self.constraints.first_due(arrays.t[i:])
            end = n if due is None else i + due + 1
            # (the ranges are the sensor's: checked on its own axes)
            k = gate.check_run(arrays.t[i:end], arrays.finite[i:end], arrays.f[i:end], arrays.w[i:end])
            if k:
                self._imu_run(*body, i, i + k, ins, out)
                i += k
            if i < n:  # a sample the gate does not pass plainly (or one after a gap): as on_imu
                out.extend(self._gated(samples[i]))  # (a host's samples may be made on access: once)
                i += 1
        return out

    def _imu_run(
        self,
        samples: Sequence[ImuSample],
        arrays: SampleArrays,
        a: int,
        b: int,
        ins: InsComponent,
        out: FusionOutput,
    ) -> None:
        """Samples ``a`` to ``b - 1``, passed by the gate, body frame, the filter aligned and no fix waiting.

        The INS integrates them in one call; the covariance is propagated over
        them in one :meth:`ErrorStateEKF.predict_many`, and the outputs are
        what :meth:`_on_ins_state` gives for each (it is what runs when the run
        has a sample it does not cover: a state missing, scale-factor states,
        ``publish_tf``, ``output.rate``, an interval beyond the gate's).
        """
        run = samples[a:b]
        sub = SampleArrays(arrays.t[a:b], arrays.f[a:b], arrays.w[a:b], arrays.finite[a:b])
        block = ins.step_block(run, sub)
        self.constraints.add_many(sub.t, sub.f, sub.w)
        if self._run_outputs(run, sub, block, out):
            if self.constraints.due(sub.t[-1]):
                out.extend(self._constrain(run[-1]))
        else:
            window = self._imu_window()
            imu = self._imu
            made = block.per_sample()
            k, m = 0, len(made)
            for j, s in enumerate(run):
                imu.append(s.t, s)
                imu.trim(s.t - window)
                if k < m and made[k][0] == j:
                    _, nav, w = made[k]
                    if self.share_ins:
                        out.ins.append((nav, w))
                    k += 1
                    out.extend(self._on_ins_state(nav, s))

    def _run_outputs(
        self, run: Sequence[ImuSample], sub: SampleArrays, block: StateBlock, out: FusionOutput
    ) -> bool:
        """:meth:`_on_ins_state` of every state of a run at once; False (nothing done) if it cannot."""
        assert (
            self.ekf is not None and self.nav is not None and self.config is not None and self.map is not None
        )
        n = len(run)
        if (
            len(block.runs) != 1  # (the states of one integration: arrays, no state objects)
            or block.states
            or len(block.runs[0][0]) != n
            or self.odom_frame is not None
            or float(self.values["output.rate"]) > 0.0
        ):
            return False
        prev = self.nav
        t = sub.t
        tau_a = np.empty(n)  # (np.diff with prepend, without its overhead)
        tau_a[0] = t[0] - prev.t
        np.subtract(t[1:], t[:-1], out=tau_a[1:])
        if not (tau_a.min() > STAMP_TOLERANCE and tau_a.max() <= 1.5 * self.gate.interval):
            return False  # a state not newer, or an interval _on_ins_state bridges as a gap
        _, ts, r_a, v_a, C_a, w_a = block.runs[0]
        C_prev = np.concatenate([prev.C_b_e[None], C_a[:-1]])
        r_prev = np.concatenate([prev.r_e[None], r_a[:-1]])
        P9 = self.ekf.P[:9, :9].copy()
        w = self._w(sub.w)
        f = compensate(sub.f, self.b_a, self.s_a)
        propagated = self.ekf.predict_many(C_prev, r_prev, f, tau_a.tolist(), w if self.ekf.n_scale else None)
        if not finite(r_a, v_a, C_a, self.ekf.P):
            self._poisoned = True  # nothing of it published (_reset_nonfinite)
            return True
        v = self.values
        gyro_sigma = self.config.noise.gyroscope_noise_density / math.sqrt(self._dt)
        service, base, map_frame, frame = (
            self._service_out(),
            str(v["base_frame"]),
            str(v["map_frame"]),
            self.map,
        )
        # The covariance of each output: the one after the last propagation at or before it.
        if self.runs:
            P_u = [P9, *(P[:9, :9].copy() for _, P in propagated)]
            index = np.searchsorted([j for j, _ in propagated], np.arange(n), side="right")
            if self.share_ins:
                out.ins.append(InsRun(ts, r_a, v_a, C_a, w_a))
            out.fused.append(
                FusedRun(ts, r_a, v_a, C_a, w, P_u, index, gyro_sigma, frame, service, base, map_frame)
            )
        else:
            states = list(map(NavState, ts, r_a, v_a, C_a))
            Ps: list[NDArray] = []
            for j, P in propagated:
                Ps.extend([P9] * (j - len(Ps)))
                P9 = P[:9, :9].copy()
            Ps.extend([P9] * (n - len(Ps)))
            if self.share_ins:
                out.ins.extend(zip(states, w_a, strict=True))
            same = (gyro_sigma, frame, service, base, map_frame)
            out.fused.extend(map(FusedState, states, w, Ps, *(repeat(x, n) for x in same)))
        # The samples and states in runs up to each diagnostics stamp (they read the newest sample).
        window, keep = self._imu_window(), float(v["ins.buffer_length"])
        period = float(v["diagnostics_period"])
        imu, navs = self._imu, self._navs
        start, last = 0, self._last_diag_t
        for j, tj in enumerate(ts):
            if tj - last < period and j < n - 1:
                continue
            part = slice(start, j + 1)
            imu.extend(ts[part], run[part])
            imu.trim(tj - window)
            navs.extend(ts[part], Rows(NavState, ts[part], r_a[part], v_a[part], C_a[part]))
            navs.trim(tj - keep)
            start = j + 1
            self.nav, self._last_ins_t = NavState(tj, r_a[j], v_a[j], C_a[j]), tj
            if tj - last >= period:
                out.extend(self._diagnostics(tj, force=False))
                last = self._last_diag_t
        return True

    def _imu_window(self) -> float:
        """Length of the IMU history kept (levelling, course window and INS buffer), s."""
        v = self.values
        levelling = max(float(v["init.levelling_time"]), float(v["init.course_window"]))
        return levelling + float(v["ins.buffer_length"])

    def _after_gate(self, s: ImuSample, verdict: str, gaps: int) -> FusionOutput:
        """The rest of :meth:`on_imu` once the gate has judged ``s`` (``gaps``: its gap count before)."""
        out = FusionOutput()
        if verdict == LOOP:
            return self._restart(s)
        if verdict in (INVALID, RANGE) and self._throttle.allow(verdict, self.gate.last_t):
            out.log.append((DIAG_WARN, (
                f"{self.values['imu_topic']}: sample dropped, {self.gate.last_problem} "
                f"({self.gate.counts[verdict]} {verdict.replace('_', ' ')} in all)"
            )))  # fmt: skip
        if verdict != OK:
            return out
        if self.gate.gaps > gaps:
            out.log.append((DIAG_WARN, f"IMU gap of {self.gate.last_gap:.2f} s at t={s.t:.3f} s: bridged"))
        s = self.mounting.apply(s)
        self._imu.append(s.t, s)
        self._imu.trim(s.t - self._imu_window())
        self.constraints.add(s.t, np.asarray(s.f_ib_b, float), np.asarray(s.w_ib_b, float))
        if self.internal:
            assert self.ins is not None
            nav = self.ins.step(s)
            if nav is not None:
                if self.share_ins:
                    out.ins.append((nav, self.ins.w_ib_b))
                out.extend(self._on_ins_state(nav, s))
        else:
            while self._early_ins and self._early_ins[0].t <= s.t + STAMP_TOLERANCE:
                out.extend(self.on_ins_odom(self._early_ins.popleft()))
            if self.aligned and s.t - self._last_ins_t > float(self.values["ins.timeout"]):
                out.extend(self._diagnostics(s.t, force=False))
        if not self.aligned:
            self.aligner.on_imu(s)  # (the aligner solves at fixes)
            out.extend(self._diagnostics(s.t, force=False))
        while self._early and self._early[0].t <= s.t + STAMP_TOLERANCE:
            out.extend(self._take_fix(self._early.popleft()))
        out.extend(self._take_velocities())
        return out

    @_guarded
    def on_fix(self, fix: GnssFix) -> FusionOutput:
        """A ``/gps/fix`` message: the filter's input (:meth:`_on_fix`), the datum and ``/odometry/gps``.

        With ``datum: []`` the first valid fix is the map origin (``/datum``).
        Once aligned, each valid fix is also published in the map frame
        (``/odometry/gps``, moved to the body origin by the lever arm).
        """
        out = FusionOutput()
        problem = self._fix_problem(fix)
        valid = problem is None
        if valid:
            self._service |= int(fix.service)
            if self.map is None:
                first = MapFrame.at(fix.lat_rad, fix.lon_rad, fix.alt_m)
                out.extend(self._set_map(first, fix.t, fix.service))
            elif self._datum_pending:  # the datum parameter: announced with the first fix
                out.extend(self.pending_datum(fix.t))
        out.extend(self._on_fix(fix, problem))
        usable = self.map is not None and self.nav is not None and self.config is not None
        if valid and usable and not self._poisoned:
            assert self.map is not None and self.nav is not None and self.config is not None
            v = self.values
            out.gps_odom.append(
                self.map.gps_odom(
                    fix,
                    self._fix_covariance(fix),
                    self.nav.C_b_e,
                    self.config.lever_arm,
                    str(v["base_frame"]),
                    str(v["map_frame"]),
                )
            )
        out.extend(self._take_velocities())  # those that waited for this fix
        return out

    def _on_fix(self, fix: GnssFix, problem: str | None) -> FusionOutput:
        """A ``/gps/fix`` message; unusable ones (:func:`fix_problem`) are counted and dropped.

        A fix is taken once the IMU stream has reached its stamp, after the output
        of that IMU sample. DDS gives no order between two topics, so a fix may
        arrive before or after the IMU sample of the same stamp; either way the
        result is the same, and the same as offline, where the bag's log time
        orders them.
        """
        self._fixes_received += 1
        if problem is not None:
            self.counters.fixes_invalid += 1
            self._invalid_reason = problem
            if fix.status < STATUS_FIX or problem == "zero latitude and longitude":
                return FusionOutput()  # a receiver without a fix says so: the status line tells
            return self._refused("fix", f"{self.values['gnss_topic']}: fix refused, {problem}")
        self._fixes_valid += 1
        if not self._imu or self._imu.stamp(-1) < fix.t - STAMP_TOLERANCE:
            # In stamp order: one stamped ahead must not hold back those before it.
            self._early.insert(bisect.bisect_right([f.t for f in self._early], fix.t), fix)
            while self._early[0].t < fix.t - float(self.values["ins.buffer_length"]):
                self._early.popleft()  # no IMU for that long: nothing to fuse them with
                self.counters.fixes_too_old += 1
            return FusionOutput()
        return self._take_fix(fix)

    def _fix_problem(self, fix: GnssFix) -> str | None:
        """:func:`~insgps_ros.graph.inputs.fix_problem`, or a stamp ahead of the IMU stream."""
        return fix_problem(fix) or self._ahead(fix.t)

    def _ahead(self, t: float) -> str | None:
        """Why a measurement stamped ``t`` cannot be from this IMU stream's time, or None."""
        if self._imu and not t <= self._imu.stamp(-1) + AHEAD_LIMIT:
            return f"stamped {t - self._imu.stamp(-1):.3g} s after the newest IMU sample"
        return None

    def _refused(self, cause: str, line: str) -> FusionOutput:
        """A refused input's WARN line, at most once per 10 s of the IMU stream per ``cause``."""
        out = FusionOutput()
        if self._throttle.allow(cause, self.gate.last_t):
            out.log.append((DIAG_WARN, line))
        return out

    def on_undecodable(self, topic: str, reason: str, count: int = 1) -> FusionOutput:
        """The host could not decode ``count`` messages of ``topic`` (the last: ``reason``): counted, a WARN
        once per 10 s."""
        n = self.undecodable[topic] = self.undecodable.get(topic, 0) + count
        return self._refused(f"undecodable {topic}", f"{topic}: message undecodable, {reason} ({n} in all)")

    def _take_fix(self, fix: GnssFix) -> FusionOutput:
        """A valid fix the IMU has caught up with: to the aligner, fused, or queued for its INS state."""
        out = FusionOutput()
        if fix.t <= self._last_stamp + STAMP_TOLERANCE:
            self.counters.fixes_stale += 1  # a stamp not newer than the last fix's: a repeated message
            return out
        self._last_stamp = fix.t
        if fix.cov_type == COVARIANCE_TYPE_UNKNOWN and not self._default_sigma_logged:
            self._default_sigma_logged = True
            out.log.append(
                (
                    DIAG_WARN,
                    f"{self.values['gnss_topic']}: covariance type UNKNOWN, using gnss.default_sigma_h "
                    f"{float(self.values['gnss.default_sigma_h']):.2f} m and gnss.default_sigma_v "
                    f"{float(self.values['gnss.default_sigma_v']):.2f} m (set them to the receiver's "
                    "accuracy)",
                )
            )
        if not self.aligned:
            self.aligner.on_fix(fix)
        if self.aligned and self.navs_cover(fix.t):
            # The INS state at (or just after) the fix stamp is in hand: fuse now.
            out.extend(self._fuse(fix))
            return out
        self._fixes.append(fix)
        if not self.aligned:
            out.extend(self._try_align())
        return out

    @_guarded
    def on_velocity(self, vel: GnssVelocity) -> FusionOutput:
        """A GNSS velocity (``gnss_velocity_topic``): fused with the lever arm (Groves eq. 14.105).

        As a fix (:meth:`_on_fix`), a velocity is fused once the state at its
        stamp is in hand, and after the fixes stamped up to it: DDS gives no
        order between topics, so the velocity of an epoch may arrive before the
        IMU sample (or ``/ins/odom`` state) of its stamp, or before that epoch's
        fix is fused; either way the result is the same, and offline's.
        """
        problem = velocity_problem(vel, self.limits) or self._ahead(vel.t)
        if problem is not None:
            self.counters.velocities_invalid += 1
            topic = self.values.get("gnss_velocity_topic") or "GNSS velocity"
            return self._refused("velocity", f"{topic}: velocity refused, {problem}")
        self._velocities.append(vel)
        while self._velocities[0].t < vel.t - float(self.values["ins.buffer_length"]):
            self._velocities.popleft()  # no state for that long: nothing to fuse them with
            if self.aligned:
                self.counters.fixes_too_old += 1
        return self._take_velocities()

    def _take_velocities(self) -> FusionOutput:
        """The waiting velocities whose state is in hand and whose epoch's fixes are fused, in order."""
        out = FusionOutput()
        while self._velocities:
            t = self._velocities[0].t + STAMP_TOLERANCE
            fix_waits = (self._early and self._early[0].t <= t) or (self._fixes and self._fixes[0].t <= t)
            if not self.aligned or fix_waits or not self.navs_cover(self._velocities[0].t):
                break
            out.extend(self._fuse_velocity(self._velocities.popleft()))
        return out

    def _fuse_velocity(self, vel: GnssVelocity) -> FusionOutput:
        """Fuse one velocity at the state of its stamp (:meth:`on_velocity`)."""
        out = FusionOutput()
        if not self.aligned:
            return out
        assert self.ekf is not None and self.nav is not None and self.config is not None
        at = next((n for n in reversed(self._navs) if n.t <= vel.t + STAMP_TOLERANCE), None)
        sample = None if at is None else self._sample_at(at.t)
        if at is None or sample is None:
            self.counters.fixes_too_old += 1
            return out
        lat, lon, _ = ecef_to_geodetic(at.r_e)
        C = C_n_e(float(lat), float(lon))
        w = self._w(np.asarray(sample.w_ib_b, float))
        z, H = velocity_measurement(at, w, self.config.lever_arm, C @ vel.v_enu)
        sigma = float(self.values["gnss.velocity_sigma"])
        R_enu = vel.cov_enu if vel.cov_enu is not None else sigma**2 * np.eye(3)
        # Horizontal only when the receiver gives no vertical velocity (NMEA: course and speed).
        rows = 3 if vel.cov_enu is not None and R_enu[2, 2] > 0.0 else 2
        Ct = C.T[:rows]
        self.ekf.flush()
        before = (self.ekf.x.copy(), self.ekf.P.copy(), self.ekf.Phi_since.copy())
        result = self.ekf.update(Ct @ z, Ct @ H, R_enu[:rows, :rows], self.config.gate_probability)
        if not result.accepted:
            self.counters.velocities_rejected += 1
            return out
        self.counters.velocities_accepted += 1
        self._record(before, at)
        out.extend(self._feed_back(at))
        return out

    def navs_cover(self, t: float) -> bool:
        """True if the state at stamp ``t`` is in hand (at or before the latest state)."""
        return self.nav is not None and self.nav.t >= t - STAMP_TOLERANCE

    def _restart(self, s: ImuSample) -> FusionOutput:
        """Time jumped back, or too far forward to bridge (a looped bag, a restarted driver): start over."""
        way = "forward" if s.t > self.gate.jump_from else "back"
        recorder, loops, counters = self.recorder, self.loops + 1, self.counters
        kept = (self._throttle, self.undecodable, self.imu_publishers)
        self.__init__(self.values, self.share_ins, self.runs)  # type: ignore[misc]
        self.recorder, self.loops, self.counters = recorder, loops, counters
        self._throttle, self.undecodable, self.imu_publishers = kept
        out = self.on_imu(s)
        out.log.append((DIAG_WARN, f"time jumped {way} to t={s.t:.3f} s (bag loop?): filter restarted"))
        return out

    def _reset_nonfinite(self) -> FusionOutput:
        """The state or covariance was not finite (nothing of it published): align again, as at start.

        The screening (gate, limits), the map frame, ``odom`` and the counters
        are kept, and the recent IMU samples go to the new aligner, so the filter
        re-initialises at the next fixes.
        """
        t = self.gate.last_t
        samples = list(self._imu)
        kept = (
            self.recorder, self.loops, self.counters, self._throttle, self.undecodable, self.imu_publishers,
            self.gate, self.map, self._datum_pending, self.odom_frame, self._service,
        )  # fmt: skip
        self.__init__(self.values, self.share_ins, self.runs)  # type: ignore[misc]
        (
            self.recorder, self.loops, self.counters, self._throttle, self.undecodable, self.imu_publishers,
            self.gate, self.map, self._datum_pending, self.odom_frame, self._service,
        ) = kept  # fmt: skip
        self.counters.filter_resets += 1
        for s in samples:  # screened, in the body frame: the levelling window of the next alignment
            self._imu.append(s.t, s)
            self.aligner.on_imu(s)
            if self.ins is not None:
                self.ins.step(s)
        out = FusionOutput()
        if self._throttle.allow("not finite", t):
            out.log.append((DIAG_ERROR, (
                f"filter state or covariance not finite at t={t:.3f} s: not published, the filter "
                f"re-initialises at the next fixes ({self.counters.filter_resets} in all)"
            )))  # fmt: skip
        return out

    @_guarded
    def on_ins_odom(self, odom: Odom) -> FusionOutput:
        """An ``/ins/odom`` state (external mode).

        The INS and the fusion both subscribe to the IMU, and either may get a
        sample first: a state whose IMU sample has not come yet waits for it.
        """
        if self.internal or not self.aligned:
            return FusionOutput()
        problem = odom_problem(odom, self.limits) or self._ahead(odom.t)
        if problem is not None:
            self.counters.ins_odom_invalid += 1
            return self._refused("ins_odom", f"/ins/odom state refused, {problem}")
        if not self._imu or self._imu.stamp(-1) < odom.t - STAMP_TOLERANCE:
            self._early_ins.append(odom)
            while self._early_ins[0].t < odom.t - float(self.values["ins.buffer_length"]):
                self._early_ins.popleft()  # the IMU stopped: those samples are not coming
            return FusionOutput()
        ins_nav = odom_to_nav(odom)
        sample = self._sample_at(ins_nav.t)
        if sample is None:  # its IMU sample was lost here, or was screened out
            return FusionOutput()
        self._detect_applied(ins_nav)
        self._ins_nav = ins_nav
        out = FusionOutput()
        # Samples the INS did not publish a state for (it was not initialised yet, or a
        # message was lost): step through them with the fusion's own integration.
        assert self.nav is not None
        skipped = []
        for s in reversed(self._imu):  # newest first: stop at the last state in hand
            if s.t <= self.nav.t + STAMP_TOLERANCE:
                break
            if s.t < ins_nav.t - STAMP_TOLERANCE:
                skipped.append(s)
        for s in reversed(skipped):
            out.extend(self._on_ins_state(self._integrate(self.nav, s), s))
        nav = ins_nav
        c = self._pending
        if c is not None and ins_nav.t > c.shadow.t + STAMP_TOLERANCE:
            c.shadow = nav = self._integrate(self.nav, sample)
        elif self.nav.t < ins_nav.t - 1.5 * self._dt:
            nav = self._integrate(self.nav, sample)
        out.extend(self._on_ins_state(nav, sample))
        return out

    def _w(self, w_raw: NDArray) -> NDArray:
        """Angular rate compensated with the current gyro estimates (bias, scale, misalignment), rad/s."""
        if self._G_g is not None:
            return (w_raw - self.b_g) @ self._G_g.T  # (one sample or rows of samples)
        return compensate(w_raw, self.b_g, self.s_g)

    def _integrate(self, nav: NavState, s: ImuSample) -> NavState:
        """What the INS computes from ``nav`` with sample ``s`` and the current bias estimates."""
        return mechanise(
            nav,
            compensate(np.asarray(s.f_ib_b, float), self.b_a, self.s_a),
            self._w(np.asarray(s.w_ib_b, float)),
            s.t,
        )

    # ------------------------------------------------------------------ alignment

    def _try_align(self) -> FusionOutput:
        """Start the filter once the aligner has an initial solution (:mod:`insgps_ros.graph.align`)."""
        out = FusionOutput()
        a = self.aligner.solve()
        if a is None:
            self._align_status = self.aligner.status
            return out
        self._fixes.clear()
        while self._velocities and self._velocities[0].t < a.nav.t - STAMP_TOLERANCE:
            self._velocities.popleft()  # before the filter's start: nothing to fuse them into
        config = filter_config(self.values, a.position_sigma)
        self.config = c = replace(
            config,
            init_heading_sigma=a.heading_sigma,
            init_velocity_sigma=a.velocity_sigma,
            init_tilt_sigma=a.tilt_sigma,
        )
        nav = a.nav
        P0 = c.initial_covariance(nav, a.C_level_e)
        self.ekf = ErrorStateEKF(c.noise, P0, c.gnss_process, nav.r_e, c.propagation_interval, c.error_states)
        if self.ekf.n_scale:
            self.s_a, self.s_g = np.zeros(3), np.zeros(3)
            if self.ekf.n_scale == 12:
                self.m_g = np.zeros(6)
                self._G_g = np.eye(3)
        if self.map is None:  # (the datum is set at the first valid fix: on_fix)
            out.extend(self._set_map(MapFrame.at(a.fix.lat_rad, a.fix.lon_rad, a.fix.alt_m), a.fix.t))
        self.nav = nav
        self._navs.append(nav.t, nav)
        self._dt = _interval(self._imu)
        self._prev_ins = nav
        self._last_fix_t = a.fix.t
        self._last_ins_t = nav.t
        rpy = np.degrees(dcm_to_euler(C_e_n(a.fix.lat_rad, a.fix.lon_rad) @ nav.C_b_e))
        out.log.append(
            (
                DIAG_OK,
                f"aligned at t={nav.t:.3f} s: roll {rpy[0]:.2f} deg, pitch {rpy[1]:.2f} deg, heading "
                f"{(90.0 - rpy[2]) % 360.0:.1f} +- {math.degrees(a.heading_sigma):.1f} deg ({a.source}); "
                f"tilt +- {math.degrees(a.tilt_sigma):.2f} deg ({a.level}), velocity "
                f"{float(np.linalg.norm(nav.v_e)):.2f} +- {a.velocity_sigma:.2f} m/s",
            )
        )
        if self.recorder is not None:
            P0, x0 = self.ekf.P.copy(), self.ekf.x.copy()
            self.recorder(
                EpochRecord(
                    *(nav.t, nav, self.b_a, self.b_g, x0, P0, x0, P0, np.eye(self.ekf.n)),
                    *(self.s_a, self.s_g, self.m_g, self.ekf.n_gm),
                )
            )
        out.extend(self._send_correction(nav, first=True))
        out.extend(self._publish(nav))
        # The solution is at the fix's epoch: samples that came after it are integrated now,
        # as they would have been had the fix come first (the INS re-integrates them too).
        for s in [s for s in self._imu if s.t > nav.t + STAMP_TOLERANCE]:
            out.extend(self._on_ins_state(self._integrate(self.nav, s), s))
        return out

    # ------------------------------------------------------------------ filter

    def _sample_at(self, t: float) -> ImuSample | None:
        for s in reversed(self._imu):
            if abs(s.t - t) <= STAMP_TOLERANCE:
                return s
            if s.t < t:
                break
        return None

    def _detect_applied(self, nav: NavState) -> None:
        """Mark the pending correction applied if the INS position jumped (trapezoidal-rule test)."""
        prev = self._prev_ins
        self._prev_ins = nav
        if self._pending is None or prev is None or nav.t <= prev.t:
            return
        jump = nav.r_e - prev.r_e - 0.5 * (nav.t - prev.t) * (prev.v_e + nav.v_e)
        if float(np.max(np.abs(jump))) > JUMP_THRESHOLD:
            self._pending = None

    def _on_ins_state(self, nav: NavState, sample: ImuSample) -> FusionOutput:
        """Propagate the covariance to ``nav.t``, fuse due fixes, publish."""
        assert self.ekf is not None and self.nav is not None and self.config is not None
        out = FusionOutput()
        prev = self.nav
        if nav.t <= prev.t + STAMP_TOLERANCE:
            return out
        self._last_ins_t = nav.t
        f = compensate(np.asarray(sample.f_ib_b, float), self.b_a, self.s_a)
        tau = nav.t - prev.t
        if self.s_g is None:
            self.ekf.predict(prev, f, tau)
        else:
            self.ekf.predict(prev, f, tau, self._w(np.asarray(sample.w_ib_b, float)))
        interval = self.gate.interval
        if tau > 1.5 * interval:
            self._bridge_gap(tau - interval, interval)
        self.nav = nav
        self._navs.append(nav.t, nav)
        self._navs.trim(nav.t - float(self.values["ins.buffer_length"]))
        # The output at a fix epoch is the state before that fix is fused, whichever of the
        # fix and the INS state arrived first (see on_fix).
        out.extend(self._publish(self.nav))
        out.extend(self._diagnostics(nav.t, force=False))
        while self._fixes and self._fixes[0].t <= nav.t + STAMP_TOLERANCE:
            out.extend(self._fuse(self._fixes.popleft()))
        out.extend(self._take_velocities())
        if self.constraints.due(nav.t):
            out.extend(self._constrain(sample))
        return out

    def _constrain(self, sample: ImuSample) -> FusionOutput:
        """Fuse the motion constraints due at the newest state (:mod:`insgps_ros.graph.constraints`).

        Each is an update of its own at the newest state, fed back as a fix is
        (:meth:`_feed_back`), so that a GNSS outage is bridged with them.
        """
        assert self.ekf is not None and self.nav is not None and self.config is not None
        out = FusionOutput()
        w = self._w(np.asarray(sample.w_ib_b, float))
        fused = self._gnss_age() <= OUTAGE_AFTER
        for m in self.constraints.measurements(self.nav, w, self._w, fused):
            self.ekf.flush()
            at = self.nav
            before = (self.ekf.x.copy(), self.ekf.P.copy(), self.ekf.Phi_since.copy())
            result = self.ekf.update(m.z, m.H, m.R, self.config.gate_probability)
            c = self.counters
            counts = c.constraints_accepted if result.accepted else c.constraints_rejected
            counts[m.kind] = counts.get(m.kind, 0) + 1
            if result.accepted:
                self._record(before, at)
                out.extend(self._feed_back(at))
        return out

    def _bridge_gap(self, gap: float, interval: float) -> None:
        """IMU samples were missing for ``gap`` s: the covariance covers what the motion may have done.

        The INS bridged the gap with the sample after it; the error of that bridge
        is sized from the motion seen before the gap (:meth:`ErrorStateEKF.add_imu_gap`),
        so the fixes after it pull the solution back instead of being rejected.
        """
        assert self.ekf is not None and self.config is not None
        n = self.config.noise
        white = np.diag(
            [n.accelerometer_noise_density**2 / interval] * 3 + [n.gyroscope_noise_density**2 / interval] * 3
        )
        self.ekf.add_imu_gap(gap, white)

    def _fix_covariance(self, fix: GnssFix) -> NDArray:
        """The fix covariance to use (ENU, m^2): reported, or the parameters' when UNKNOWN."""
        if fix.cov_type == COVARIANCE_TYPE_UNKNOWN or not np.all(np.isfinite(fix.cov_enu)):
            h, v = float(self.values["gnss.default_sigma_h"]), float(self.values["gnss.default_sigma_v"])
            return np.diag([h * h, h * h, v * v])
        cov = np.array(fix.cov_enu, float)
        return np.diag(np.diag(cov)) if fix.cov_type <= COVARIANCE_TYPE_DIAGONAL_KNOWN else cov

    def _fuse(self, fix: GnssFix) -> FusionOutput:
        assert self.ekf is not None and self.nav is not None and self.config is not None
        out = FusionOutput()
        if (
            self._pending is not None
            and not self.internal
            and self.nav.t > self._pending.sent + STAMP_TOLERANCE
        ):
            self._recover_lost(self._pending)
            self._pending = None
            out.log.append(
                (DIAG_WARN, f"correction at t={self.nav.t:.3f} s not applied by the INS: recovered")
            )
        # A late fix is used at its own stamp: the newest state at or before it.
        at_fix = next((n for n in reversed(self._navs) if n.t <= fix.t + STAMP_TOLERANCE), None)
        if at_fix is not None and fix.t - at_fix.t > 1.5 * self.gate.interval:
            at_fix = None  # stamped inside an IMU gap: no INS state to compare it with
        if at_fix is None:
            self.counters.fixes_too_old += 1
            return out
        self._fix_stamps.append(fix.t)
        if len(self._fix_stamps) >= 3:
            st = list(self._fix_stamps)
            self._fix_interval = float(statistics.median([b - a for a, b in pairwise(st)]))
        if self._frozen(fix, at_fix):
            self.counters.fixes_frozen += 1
            self._frozen_run += 1
            return out
        self._frozen_run = 0
        self.ekf.flush()
        before = (self.ekf.x.copy(), self.ekf.P.copy(), self.ekf.Phi_since.copy())
        cov = self._fix_covariance(fix)
        result = fuse_position(self.ekf, at_fix, self.config, fix.t, fix.lat_rad, fix.lon_rad, fix.alt_m, cov)
        out.log.extend(self._outage_ended(fix.t))
        self._last_fix_t = fix.t
        self.counters.last_nis = result.nis
        if not result.accepted:
            self.counters.fixes_rejected += 1
            if not self._run:
                # The fix before was accepted one interval ago and the innovation stepped beyond both
                # fixes' noise: the fixes jumped, not the INS (an INS that drifts away makes the
                # innovations grow from fix to fix, not step). Believed only much later.
                self._run_jumped = fix.t - self._last_accepted_t <= 2.5 * self._fix_interval and (
                    self._innovation_stepped(result.innovation, fix, cov)
                )
                if self._run_jumped:
                    self.counters.fixes_jumped += 1
                    jump = float(np.linalg.norm(result.innovation))
                    out.log.append((DIAG_WARN, f"GNSS fix jumped {jump:.1f} m at t={fix.t:.3f} s: rejected"))
            self._run.append((fix, cov))
            self._rejected_since = min(self._rejected_since, fix.t)
            key = "gnss.jump_reinit_after" if self._run_jumped else "gnss.reinit_after"
            while self._run and self._run[0][0].t < fix.t - float(self.values[key]):
                self._run.popleft()
            if fix.t - self._rejected_since >= float(self.values[key]):
                out.extend(self._reinitialise(fix, cov, key))
            return out
        self._rejected_since = math.inf
        self._run.clear()
        self._last_accepted_t = fix.t
        self._last_innovation = (result.innovation, self._white_R(fix, cov))
        self.counters.fixes_accepted += 1
        self._record(before, at_fix)
        out.extend(self._feed_back(at_fix))
        return out

    def _white_R(self, fix: GnssFix, cov: NDArray) -> NDArray:
        assert self.config is not None
        return white_gnss_covariance_e(cov, fix.lat_rad, fix.lon_rad, self.config)

    def _innovation_stepped(self, innovation: NDArray, fix: GnssFix, cov: NDArray) -> bool:
        """True if the innovation differs from the last accepted one beyond both fixes' white noise."""
        if self._last_innovation is None:
            return False
        y0, R0 = self._last_innovation
        d = innovation - y0
        S = R0 + self._white_R(fix, cov)
        gate = chi2_threshold(float(self.values["gnss.gate_probability"]), 3)
        return float(d @ np.linalg.solve(S, d)) > gate

    def _frozen(self, fix: GnssFix, at: NavState) -> bool:
        """True if ``fix`` repeats the last position to the last digit while the INS has moved.

        Some receivers repeat their last position with fresh stamps when they
        lose lock. A repeat is believed (a receiver's static hold) unless the INS
        has moved more than 3 sigma since that position first came: its
        horizontal speed times the time, against the speed's sigma times the
        time (and 0.1 m).
        """
        assert self.ekf is not None
        pos = (fix.lat_rad, fix.lon_rad, fix.alt_m)
        if self._repeat is None or self._repeat[0] != pos:
            self._repeat = (pos, fix.t)
            return False
        dt = fix.t - self._repeat[1]
        C = C_e_n(fix.lat_rad, fix.lon_rad)
        v_h = (C @ at.v_e)[:2]
        P_h = (C @ self.ekf.P[DV, DV] @ C.T)[:2, :2]
        moved = float(np.linalg.norm(v_h)) * dt
        return moved > max(3.0 * math.sqrt(float(np.trace(P_h))) * dt, 0.1)

    def _feed_back(self, at: NavState) -> FusionOutput:
        """Close the loop at the update's epoch ``at`` (the state the measurement was taken with).

        The error estimate is removed from ``at`` (Groves eq. 14.7-14.10) and the
        samples since are integrated again with the new bias estimates, as the INS
        does with the correction (stamped ``at.t``): a measurement that came after
        later IMU samples gives the trajectory it would have given on time.
        """
        assert self.ekf is not None and self.nav is not None
        b_a, b_g, s_a, s_g = self.b_a, self.b_g, self.s_a, self.s_g
        corrected, self.b_a, self.b_g = self.ekf.correct(at, b_a, b_g)
        if s_a is not None and s_g is not None:
            self.s_a, self.s_g = self.ekf.correct_scale(s_a, s_g)
            if self.m_g is not None:
                self.m_g = self.ekf.correct_misalignment(self.m_g)
                self._G_g = gyro_compensation(self.s_g, self.m_g)
        self._navs.clear()  # older states predate the correction
        self._navs.append(corrected.t, corrected)
        nav = corrected
        for s in self._samples_after(corrected.t, self.nav.t):
            nav = self._integrate(nav, s)
            self._navs.append(nav.t, nav)
        self.nav = nav
        if not self.internal:
            # A correction sent at this same instant (fixes fused one after the other) and not
            # yet seen applied is superseded: this one is absolute, the bias changes add up.
            prev = self._pending if self._pending is not None and self._pending.sent >= nav.t else None
            d_a, d_g = (prev.d_b_a, prev.d_b_g) if prev is not None else (0.0, 0.0)
            self._pending = _Correction(corrected.t, self.b_a - b_a + d_a, self.b_g - b_g + d_g, nav, nav.t)
            if s_a is not None and s_g is not None and self.s_a is not None and self.s_g is not None:
                e_a, e_g = (prev.d_s_a, prev.d_s_g) if prev is not None else (0.0, 0.0)
                self._pending.d_s_a, self._pending.d_s_g = self.s_a - s_a + e_a, self.s_g - s_g + e_g
        return self._send_correction(corrected)

    def _samples_after(self, t0: float, t1: float) -> list[ImuSample]:
        """The buffered samples stamped in ``(t0, t1]``, in time order."""
        found = []
        for s in reversed(self._imu):
            if s.t <= t0 + STAMP_TOLERANCE:
                break
            if s.t <= t1 + STAMP_TOLERANCE:
                found.append(s)
        return found[::-1]

    def _record(self, before: tuple[NDArray, NDArray, NDArray], at: NavState) -> None:
        """Give the recorder (smoother) the epoch of ``at``: the state before the update, after, and Phi."""
        if self.recorder is None:
            return
        assert self.ekf is not None
        x_minus, P_minus, Phi = before
        self.recorder(
            EpochRecord(
                at.t,
                at,
                self.b_a,
                self.b_g,
                x_minus,
                P_minus,
                self.ekf.x.copy(),
                self.ekf.P.copy(),
                Phi,
                self.s_a,
                self.s_g,
                self.m_g,
                self.ekf.n_gm,
            )
        )

    def _reinitialise(self, fix: GnssFix, cov_enu: NDArray, key: str) -> FusionOutput:
        """The gate has rejected every fix for ``key`` seconds: start again from the fixes.

        Position from the fix; velocity from the run of rejected fixes (a
        least-squares quadratic in time, its end point); the attitude kept with
        its covariance opened. The covariance of position, velocity
        and attitude is that of these sources, their correlations with the other
        states dropped: one re-initialisation brings back what an IMU gap or a
        drift spoiled, instead of a position reset the velocity and attitude then
        drag away again.
        """
        assert self.ekf is not None and self.nav is not None and self.config is not None
        out = FusionOutput()
        self.counters.reinitialisations += 1
        lat, lon = fix.lat_rad, fix.lon_rad
        C_n = C_n_e(lat, lon)
        nav = self.nav
        fixes = [f for f, _ in self._run]
        sigma_h = math.sqrt(max(float(cov_enu[0, 0]), float(cov_enu[1, 1])))
        v_enu, P_v = _track_velocity(fixes, sigma_h)
        if P_v is None:
            v_enu = C_n.T @ nav.v_e
            P_v = float(self.values["init.velocity_sigma"]) ** 2 * np.eye(3)
        v_e = C_n @ v_enu
        C_b_n = C_n.T @ nav.C_b_e
        roll, pitch, yaw = dcm_to_euler(C_b_n)
        # Attitude kept, its covariance opened: roll and pitch to REINIT_TILT_SIGMA, the heading to
        # twice init.max_heading_sigma (levelling again could not tell a steady acceleration from a
        # tilt, and the course over ground is not the heading of a vessel that crabs).
        P_psi_n = C_n.T @ self.ekf.P[PSI, PSI] @ C_n
        tilt_sigma = max(
            math.sqrt(max(float(P_psi_n[0, 0]), float(P_psi_n[1, 1]), 0.0)), math.radians(REINIT_TILT_SIGMA)
        )
        opened = 2.0 * math.radians(float(self.values["init.max_heading_sigma"]))
        heading_sigma = max(math.sqrt(max(float(P_psi_n[2, 2]), 0.0)), opened)
        speed = math.hypot(v_enu[0], v_enu[1])
        C_b_e = C_n @ euler_to_dcm(roll, pitch, yaw)
        r_ant = geodetic_to_ecef(lat, lon, fix.alt_m)
        r = r_ant - C_b_e @ self.config.lever_arm + v_e * (nav.t - fix.t)
        jump = float(np.linalg.norm(r - nav.r_e))
        self.nav = NavState(nav.t, r, v_e, C_b_e)
        P = self.ekf.P
        P[0:9, :] = 0.0
        P[:, 0:9] = 0.0
        P[DR, DR] = C_n @ cov_enu @ C_n.T
        P[DV, DV] = C_n @ P_v @ C_n.T
        P[PSI, PSI] = C_n @ np.diag([tilt_sigma**2, tilt_sigma**2, heading_sigma**2]) @ C_n.T
        self.ekf.x[:15] = 0.0
        self._rejected_since = math.inf
        self._run.clear()
        self._navs.clear()
        self._navs.append(self.nav.t, self.nav)
        if not self.internal:
            self._pending = _Correction(self.nav.t, np.zeros(3), np.zeros(3), self.nav, self.nav.t)
        out.log.append(
            (
                DIAG_WARN,
                f"GNSS rejected for {self.values[key]} s ({key}): position, velocity and attitude "
                f"re-initialised at t={nav.t:.3f} s (jump {jump:.1f} m, speed {speed:.1f} m/s, heading "
                f"{(90.0 - math.degrees(yaw)) % 360.0:.0f} +- {math.degrees(heading_sigma):.0f} deg)",
            )
        )
        out.extend(self._send_correction(self.nav))
        return out

    def _recover_lost(self, c: _Correction) -> None:
        """The INS never applied ``c``: put its remaining error back into the error state."""
        assert self.ekf is not None and self._ins_nav is not None
        self.counters.corrections_lost += 1
        ins, shadow = self._ins_nav, c.shadow
        # x describes the errors of the INS's own solution: INS - shadow, plus the filter's part.
        self.ekf.x[DR] += ins.r_e - shadow.r_e
        self.ekf.x[DV] += ins.v_e - shadow.v_e
        self.ekf.x[PSI] += dcm_to_rotvec(ins.C_b_e @ shadow.C_b_e.T)
        # The INS still uses the biases from before the correction.
        self.ekf.x[BA] -= c.d_b_a
        self.ekf.x[BG] -= c.d_b_g
        self.b_a = self.b_a - c.d_b_a
        self.b_g = self.b_g - c.d_b_g
        if self.s_a is not None and self.s_g is not None:
            self.ekf.x[self.ekf.SA] -= c.d_s_a
            self.ekf.x[self.ekf.SG] -= c.d_s_g
            self.s_a = self.s_a - c.d_s_a
            self.s_g = self.s_g - c.d_s_g
        self.nav = ins

    def _send_correction(self, nav: NavState, first: bool = False) -> FusionOutput:
        out = FusionOutput()
        if self._poisoned or not finite(nav.r_e, nav.v_e, nav.C_b_e, self.b_a, self.b_g):
            self._poisoned = True  # never sent (_reset_nonfinite)
            return out
        reset = nav_to_odom(nav, child_frame_id=str(self.values["base_frame"]))
        bias = bias_to_imu(nav.t, self.b_a, self.b_g, str(self.values["base_frame"]))
        scale = None
        if self.s_a is not None and self.s_g is not None:
            # /ins/imu_scale: the same layout as /ins/imu_bias, fractions instead of m/s^2 and rad/s.
            scale = bias_to_imu(nav.t, self.s_a, self.s_g, str(self.values["base_frame"]))
        if self.internal:
            assert self.ins is not None
            if scale is not None:
                self.ins.on_scale(scale, reintegrate=False)
                self.ins.G_g = self._G_g
            self.ins.on_bias(bias)
            self.ins.on_reset(reset)
        out.reset.append(reset)
        out.bias.append(bias)
        if scale is not None:
            out.scale.append(scale)
        return out

    # ------------------------------------------------------------------ frames, datum, set_pose

    def _init_frames(self) -> None:
        """The map frame (from ``datum``, or None until the first valid fix), ``odom``, GNSS services."""
        datum = self.values["datum"]
        self.map = MapFrame.at_deg(datum) if datum else None  # type: ignore[arg-type]
        self._datum_pending = self.map is not None  # /datum not published yet
        v = self.values
        frames = (str(v["map_frame"]), str(v["odom_frame"]), str(v["base_frame"]))
        self.odom_frame = OdomFrame(*frames) if v["publish_tf"] else None
        self._service = 0  # NavSatStatus.SERVICE_* bits of the valid fixes

    def _service_out(self) -> int:
        """``/gps/filtered``'s ``status.service``: the services of the fixes fused (GPS if they say none)."""
        return self._service or SERVICE_GPS

    def _set_map(self, frame: MapFrame, t: float, service: int = 0) -> FusionOutput:
        """Make ``frame`` the map frame; ``/datum`` and a log line say where its origin is."""
        out = FusionOutput()
        self.map = frame
        self._datum_pending = False
        out.datum.append(frame.datum_fix(t, str(self.values["map_frame"]), int(service) or SERVICE_GPS))
        lat, lon, alt = frame.lla
        out.log.append(
            (
                DIAG_OK,
                f"datum (map origin): {math.degrees(lat):.7f} deg, {math.degrees(lon):.7f} deg, {alt:.2f} m",
            )
        )
        return out

    def set_datum(self, datum: list[float], t: float) -> FusionOutput:
        """A new datum ``[lat_deg, lon_deg, alt_m]`` at run time (``ros2 param set ... datum``).

        The map frame moves: ``/odometry/filtered`` and ``/odometry/gps`` are
        in the new frame from the next output, ``/datum`` is published again, and
        the continuous ``odom`` frame absorbs the change in ``map -> odom``.
        """
        datum = check_value("datum", [float(v) for v in datum])  # type: ignore[assignment]
        if not datum:
            raise ParameterError("datum: [] (the first valid fix) only at start; give [lat, lon, alt]")
        self.values = {**self.values, "datum": datum}  # a restart keeps it
        return self._set_map(MapFrame.at_deg(datum), t)

    def pending_datum(self, t: float) -> FusionOutput:
        """The ``/datum`` message of a datum given as a parameter, once (hosts call it at start)."""
        if not self._datum_pending or self.map is None:
            return FusionOutput()
        return self._set_map(self.map, t)

    @_guarded
    def on_set_pose(self, pose: PoseStamped) -> FusionOutput:
        """``set_pose`` (robot_localization's): put the filter at a pose in the map frame.

        Position always; orientation too when its covariance is given (the
        rotation variances finite and below 1 rad^2), else the attitude is kept.
        The covariance of what is set is the message's (at least 1 mm / 1e-6
        rad), its correlations with the other states dropped; velocity and biases
        are kept. Applied to the newest state and sent to the INS as a
        correction. Before alignment it is ignored (the filter aligns on GNSS and
        ``initial_heading``), as is a pose in another frame.
        """
        frame = str(self.values["map_frame"])
        problem = pose_problem(pose)
        if problem is not None:
            self.counters.set_pose_refused += 1
            return self._refused("set_pose value", f"set_pose refused, {problem}")
        if pose.frame_id not in (frame, ""):
            self.counters.set_pose_refused += 1
            line = f"set_pose in frame {pose.frame_id!r}, not {frame!r}: ignored"
            return self._refused("set_pose frame", line)
        if not self.aligned or self.map is None or self.nav is None or self.ekf is None:
            return self._refused("set_pose early", "set_pose before the filter is aligned: ignored")
        out = FusionOutput()
        cov = np.array(pose.cov, float).reshape(6, 6)
        C_map_e = self.map.C_e_map.T
        nav = self.nav
        r_e = self.map.r0_e + C_map_e @ np.asarray(pose.position, float)
        rot_var = np.diag(cov)[3:]
        set_attitude = bool(np.all(np.isfinite(rot_var)) and np.all(rot_var < 1.0))
        C_b_e = C_map_e @ quat_to_dcm(pose.orientation_xyzw) if set_attitude else nav.C_b_e
        self.nav = NavState(nav.t, r_e, nav.v_e, C_b_e)
        P = self.ekf.P
        blocks = [(DR, cov[:3, :3], 1e-6)] + ([(PSI, cov[3:, 3:], 1e-12)] if set_attitude else [])
        for sl, c, floor in blocks:
            c_e = C_map_e @ (0.5 * (c + c.T)) @ C_map_e.T
            P[sl, :] = 0.0
            P[:, sl] = 0.0
            P[sl, sl] = c_e + floor * np.eye(3)
            self.ekf.x[sl] = 0.0
        self._navs.clear()
        self._navs.append(self.nav.t, self.nav)
        if not self.internal:
            self._pending = _Correction(self.nav.t, np.zeros(3), np.zeros(3), self.nav)
        what = "position and orientation" if set_attitude else "position"
        if self._throttle.allow("set_pose applied", nav.t):
            out.log.append((DIAG_WARN, f"set_pose: {what} set at t={nav.t:.3f} s"))
        out.extend(self._send_correction(self.nav))
        return out

    def _outage_ended(self, t: float) -> list[tuple[int, str]]:
        """The log line when a fix ends a GNSS outage (``gnss_age`` > 2 s), with its length."""
        gap = t - self._last_fix_t
        if self.aligned and math.isfinite(gap) and gap > OUTAGE_AFTER:
            return [(DIAG_OK, f"GNSS back at t={t:.3f} s after an outage of {gap:.1f} s")]
        return []

    # ------------------------------------------------------------------ outputs

    def _publish(self, nav: NavState) -> FusionOutput:
        assert self.ekf is not None and self.map is not None and self.config is not None
        out = FusionOutput()
        if self._poisoned or not finite(nav.r_e, nav.v_e, nav.C_b_e, self.ekf.P):
            self._poisoned = True  # never published (_reset_nonfinite)
            return out
        rate = float(self.values["output.rate"])
        if rate > 0.0:  # output.rate: the first state of each 1/rate interval
            interval = math.floor(nav.t * rate + 1e-6)
            if interval <= self._output_interval:
                return out
            self._output_interval = interval
        sample = self._sample_at(nav.t)
        w_raw = np.asarray(sample.w_ib_b, float) if sample is not None else np.zeros(3)
        w = self._w(w_raw)
        gyro_sigma = self.config.noise.gyroscope_noise_density / math.sqrt(self._dt)
        v = self.values
        fused = FusedState(
            nav,
            w,
            self.ekf.P[:9, :9].copy(),
            gyro_sigma,
            self.map,
            self._service_out(),
            str(v["base_frame"]),
            str(v["map_frame"]),
        )
        out.fused.append(fused)
        if self.odom_frame is not None:
            out.tf.extend(self.odom_frame.update(fused.odom()))
        return out

    def check_inputs(
        self, t_now: float, imu_silence: float | None, ins_silence: float | None = None
    ) -> FusionOutput:
        """For the live host's timer: ``/diagnostics`` now, naming missing inputs.

        Parameters
        ----------
        t_now : float
            Node clock, s (the message's stamp).
        imu_silence, ins_silence : float or None
            Node-clock seconds since the IMU and ``/ins/odom`` last arrived (None:
            never). Staleness is measured on arrival, so sensor stamps in another
            time base (a bag played without ``--clock``, a driver in GPS time)
            never make a fusing filter look stale.
        """
        return self._diagnostics(t_now, force=True, silence=(imu_silence, ins_silence))

    def _stream_silence(self) -> tuple[float | None, float | None]:
        """IMU and INS silences in the sensors' own time (stamps), for diagnostics within the stream."""
        t = self._imu.stamp(-1) if self._imu else math.nan
        return (0.0 if self._imu else None), t - self._last_ins_t

    def _gnss_age(self) -> float:
        """Sensor time since the last fix was used, s (newest IMU stamp minus the fix stamp)."""
        return (self._imu.stamp(-1) if self._imu else math.nan) - self._last_fix_t

    def _status(self, imu_silence: float | None, ins_silence: float | None) -> tuple[int, str]:
        """Level and message of the fusion's state."""
        timeout = float(self.values["ins.timeout"])
        imu_topic = str(self.values["imu_topic"])
        if imu_silence is None:  # not yet: the driver may start after this node
            return DIAG_WARN, f"no {imu_topic} received yet"
        if imu_silence > timeout:
            return DIAG_ERROR, f"no {imu_topic} for {imu_silence:.1f} s"
        if not self.aligned:
            return DIAG_WARN, self.waiting_for()
        never = ins_silence is None or math.isinf(ins_silence)
        if ins_silence is None:  # none arrived yet: the INS starts at the reset sent at alignment
            ins_silence = self._stream_silence()[1]
        if not self.internal and not ins_silence <= timeout:
            silent = "received" if never else f"for {ins_silence:.1f} s"
            return DIAG_ERROR, (
                f"no /ins/odom {silent}: start 'ros2 run insgps_ros ins_node' or set ins.mode: internal"
            )
        missing = self.gate.missing - self._missing_reported
        if missing > 0:
            return DIAG_WARN, (
                f"{missing} IMU samples missing since the last report ({self.gate.missing} in all): "
                "input queue overflow or driver"
            )
        if self._run and self._run_jumped:
            return DIAG_WARN, (
                f"GNSS jumped at t={self._rejected_since:.3f} s: {len(self._run)} fixes rejected, believed "
                f"after gnss.jump_reinit_after {float(self.values['gnss.jump_reinit_after']):.0f} s"
            )
        if self._frozen_run > 0:
            return DIAG_WARN, (
                f"GNSS frozen: the receiver repeats its position while the vessel moves ({self._frozen_run} "
                "fixes not used)"
            )
        if self._gnss_age() > 2.0:
            return DIAG_WARN, f"GNSS outage for {self._gnss_age():.1f} s: INS only"
        return DIAG_OK, "aligned"

    def waiting_for(self) -> str:
        """What the filter waits for before it can publish (not aligned yet), as one line."""
        gnss = str(self.values["gnss_topic"])
        if self._fixes_received == 0:
            return f"waiting for GNSS: nothing received on {gnss}"
        if self._fixes_valid == 0:
            return (
                f"waiting for a valid GNSS fix: all {self._fixes_received} fixes on {gnss} were invalid "
                f"({self._invalid_reason})"
            )
        return self._align_status

    def nothing_fused(self) -> str | None:
        """Why nothing fused was published (one line), or None if the filter fused fixes."""
        if self.counters.fixes_accepted > 0:
            return None
        if not self.aligned:
            return f"never aligned: {self.waiting_for()}"
        return f"aligned but no fix accepted ({self.counters.fixes_rejected} rejected by the gate)"

    def _diagnostics(
        self, t: float, force: bool, silence: tuple[float | None, float | None] | None = None
    ) -> FusionOutput:
        out = FusionOutput()
        if not force and t - self._last_diag_t < float(self.values["diagnostics_period"]):
            return out
        self._last_diag_t = t
        c = self.counters
        level_, message = self._status(*(silence or self._stream_silence()))
        self._missing_reported = self.gate.missing
        gnss_age = self._gnss_age()
        values = {
            "aligned": str(self.aligned).lower(),
            "ins_mode": str(self.values["ins.mode"]),
            "gnss_age_s": f"{gnss_age:.2f}",
            "gnss_outage": str(gnss_age > 2.0).lower(),
            "fixes_accepted": str(c.fixes_accepted),
            "fixes_rejected_by_gate": str(c.fixes_rejected),
            "fixes_invalid": str(c.fixes_invalid),
            "last_nis": f"{c.last_nis:.2f}",
            "corrections_lost": str(c.corrections_lost),
            "fixes_too_old": str(c.fixes_too_old),
            "velocities_accepted": str(c.velocities_accepted),
            "velocities_rejected_by_gate": str(c.velocities_rejected),
            "position_reinitialisations": str(c.reinitialisations),
            "fixes_frozen": str(c.fixes_frozen),
            "fixes_stale": str(c.fixes_stale),
            "fixes_jumped": str(c.fixes_jumped),
            "imu_samples_dropped": str(sum(self.gate.counts.values())),
            "imu_samples_out_of_range": str(self.gate.counts[RANGE]),
            "imu_stamps_far": str(self.gate.counts[FAR]),
            "velocities_invalid": str(c.velocities_invalid),
            "set_pose_refused": str(c.set_pose_refused),
            "ins_odom_invalid": str(c.ins_odom_invalid),
            "filter_resets": str(c.filter_resets),
            "imu_samples_missing": str(self.gate.missing),
            "imu_gaps": str(self.gate.gaps),
            "restarts": str(self.loops),
        }
        for topic, n in self.undecodable.items():
            values[f"messages_undecodable {topic}"] = str(n)
        if self.constraints.enabled:
            for kind in ("nonholonomic", "zero_velocity", "zero_rate"):
                values[f"{kind}_accepted"] = str(c.constraints_accepted.get(kind, 0))
                values[f"{kind}_rejected_by_gate"] = str(c.constraints_rejected.get(kind, 0))
            values["at_rest"] = str(self.nav is not None and self.constraints.at_rest(self.nav)).lower()
        for axis, a, g in zip("xyz", self.b_a, self.b_g, strict=True):
            values[f"accel_bias_{axis}_m_s2"] = f"{a:.3e}"
            values[f"gyro_bias_{axis}_rad_s"] = f"{g:.3e}"
        if self.s_a is not None and self.s_g is not None:
            for axis, a, g in zip("xyz", self.s_a, self.s_g, strict=True):
                values[f"accel_scale_{axis}_ppm"] = f"{a * 1e6:.1f}"
                values[f"gyro_scale_{axis}_ppm"] = f"{g * 1e6:.1f}"
        out.diagnostics.append((t, [DiagStatus("insgps_ros: fusion", level_, message, "insgps_ros", values)]))
        key = re.sub(r"[0-9.]+", "#", message.split(" for ")[0].split(":")[0])  # the kind, not the numbers
        # While nothing is fused the line is repeated now and then (a live node says why it is silent).
        repeat = not self.aligned and t - self._last_logged_t >= NOT_ALIGNED_REPORT
        if level_ != DIAG_OK and (key != self._last_logged or repeat):
            self._last_logged_t = t
            # Progress of the alignment is news, not a warning, in the log; a missing input is.
            progress = level_ == DIAG_WARN and not self.aligned and not message.startswith("no ")
            out.log.append((DIAG_OK if progress else level_, message))
        self._last_logged = key if level_ != DIAG_OK else ""
        return out


def _interval(samples: History[ImuSample]) -> float:
    """Median IMU interval of the recent samples, s (0.01 before there are two)."""
    if len(samples) < 2:
        return 0.01
    t = np.array([s.t for s in list(samples)[-20:]])
    return float(np.median(np.diff(t)))


def _track_velocity(fixes: list[GnssFix], sigma: float) -> tuple[NDArray, NDArray | None]:
    """ENU velocity at the last fix from a least-squares quadratic in time (m/s), and its covariance.

    Horizontal only (up is 0 with the horizontal variance). ``(zeros, None)``
    with fewer than 4 fixes or less than 2 s of them.

    Parameters
    ----------
    fixes : list of GnssFix
        In time order.
    sigma : float
        Horizontal 1-sigma of a fix per axis, m.
    """
    if len(fixes) < 4 or fixes[-1].t - fixes[0].t < 2.0:
        return np.zeros(3), None
    f0 = fixes[-1]
    C = C_e_n(f0.lat_rad, f0.lon_rad)
    r0 = geodetic_to_ecef(f0.lat_rad, f0.lon_rad, f0.alt_m)
    tau = np.array([f.t - f0.t for f in fixes])
    p = np.array([C @ (geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m) - r0) for f in fixes])
    A = (
        np.stack([np.ones_like(tau), tau, 0.5 * tau**2], axis=1)
        if len(fixes) >= 6
        else np.stack([np.ones_like(tau), tau], axis=1)
    )
    coef, *_ = np.linalg.lstsq(A, p[:, :2], rcond=None)
    var = sigma * sigma * float(np.linalg.inv(A.T @ A)[1, 1])
    resid = p[:, :2] - A @ coef
    dof = max(2 * len(fixes) - 2 * A.shape[1], 1)
    var *= max(1.0, float(np.sum(resid * resid)) / (dof * sigma * sigma))
    v = np.array([coef[1, 0], coef[1, 1], 0.0])
    return v, np.diag([var, var, var])
