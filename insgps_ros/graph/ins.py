"""ROS-free logic of ``ins_node``: strapdown INS in ECEF with closed-loop corrections.

The INS owns the navigation state (DESIGN.md section 5). It keeps a short
history of IMU samples and of the states it computed, so a correction stamped
``t_k`` (``/ins/reset``: the corrected state at ``t_k``; ``/ins/imu_bias``: the
bias estimates valid from ``t_k``) replaces the state at ``t_k`` and
re-integrates the samples after it. A correction is therefore exact whatever
its transport latency, and idempotent.

Before the first ``/ins/reset`` (sent by the fusion node once it has aligned)
the INS only buffers samples. A free INS (``ins.free``) takes that first reset
as its initial state and ignores every later correction.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.frames import nav_to_odom, odom_to_nav
from insgps_ros.graph.history import History, Rows
from insgps_ros.graph.inputs import HELD, LOOP, OK, RELEASE, ImuGate, Mounting
from insgps_ros.graph.params import Value
from insgps_ros.graph.plausibility import Limits, correction_problem, odom_problem
from insgps_ros.graph.types import ImuSample, Odom, SampleArrays, sample_arrays
from insgps_ros.nav.strapdown import NavState, integrate, mechanise

#: Stamps closer than this are the same instant, s (float stamps near Unix time resolve ~0.24 us).
STAMP_TOLERANCE = 1e-6


@dataclass
class StateBlock:
    """States an INS made for a block of samples (:meth:`InsComponent.step_block`).

    Attributes
    ----------
    index : list of int
        Index of the sample each state is at (the states made one sample at a time).
    states : list of NavState
        The states.
    w_ib_b : list of ndarray
        Bias-corrected angular rate of each step, rad/s.
    runs : list
        The states of one integration each, as arrays only (no state objects):
        ``(index, t, r_e, v_e, C_b_e, w_ib_b)``, sample indices, stamps (s),
        ECEF position (N, 3) m, velocity (N, 3) m/s, attitude (N, 3, 3) and
        rates (N, 3) rad/s; see :meth:`arrays`.
    """

    index: list[int]
    states: list[NavState]
    w_ib_b: list[NDArray]
    runs: list[tuple[list[int], list[float], NDArray, NDArray, NDArray, NDArray]] = field(
        default_factory=list
    )

    def add(self, i: int, state: NavState, w_ib_b: NDArray) -> None:
        """Append the state at sample ``i``."""
        self.index.append(i)
        self.states.append(state)
        self.w_ib_b.append(w_ib_b)

    def __len__(self) -> int:
        return len(self.states) + sum(len(r[0]) for r in self.runs)

    def arrays(self) -> tuple[list[float], NDArray, NDArray, NDArray, NDArray]:
        """Every state in sample order: times (s), r_e (N, 3), v_e (N, 3), C_b_e (N, 3, 3), w_ib_b (N, 3)."""
        pieces = [([i], [n.t], n.r_e[None], n.v_e[None], n.C_b_e[None], w[None])
                  for i, n, w in zip(self.index, self.states, self.w_ib_b, strict=True)]  # fmt: skip
        pieces = sorted([*pieces, *self.runs], key=lambda p: p[0][0])
        if not pieces:
            return [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
        t = [x for p in pieces for x in p[1]]
        return t, *(np.concatenate([p[k] for p in pieces]) for k in range(2, 6))  # type: ignore[return-value]

    def per_sample(self) -> list[tuple[int, NavState, NDArray]]:
        """Every state in sample order as ``(index, state, w_ib_b)``, the runs' states made as objects."""
        made = [
            (i, NavState(t, r, v, C), w)
            for index, ts, r_e, v_e, C_b_e, w_ib_b in self.runs
            for i, t, r, v, C, w in zip(index, ts, r_e, v_e, C_b_e, w_ib_b, strict=True)
        ]
        return sorted([*zip(self.index, self.states, self.w_ib_b, strict=True), *made], key=lambda x: x[0])


@dataclass
class InsCounters:
    """What the INS dropped or could not apply, for diagnostics."""

    dropped_samples: int = 0
    stale_corrections: int = 0
    corrections: int = 0
    #: Resets, bias and scale estimates refused for their values (:mod:`insgps_ros.graph.plausibility`).
    invalid_corrections: int = 0


class InsComponent:
    """Strapdown INS with a replay buffer.

    Parameters
    ----------
    buffer_length : float
        IMU history kept for re-integration, s.
    free : bool
        Ignore every correction after the initialising reset.
    mounting : Mounting, optional
        IMU frame to body frame (identity).
    gate : ImuGate, optional
        Screening of the samples (a plain gate: the in-process INS of the
        fusion gets screened samples).
    limits : Limits, optional
        What a reset's state and the bias and scale estimates may be; None: they are not checked
        (the in-process INS of the fusion, whose corrections the fusion checks itself).
    """

    def __init__(
        self,
        buffer_length: float = 5.0,
        free: bool = False,
        mounting: Mounting | None = None,
        gate: ImuGate | None = None,
        limits: Limits | None = None,
    ) -> None:
        self.buffer_length = buffer_length
        self.free = free
        self.mounting = mounting or Mounting(np.eye(3))
        self.gate = gate or ImuGate()
        self.limits = limits
        #: Why the last refused correction was refused.
        self.last_problem = ""
        self._checked_mounting: Mounting | None = None  # mounting whose identity test is in _rotate
        self._rotate = True
        self.nav: NavState | None = None
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)
        #: Scale-factor estimates (fractions) from /ins/imu_scale; None until one comes (15-state fusion).
        self.s_a: NDArray | None = None
        self.s_g: NDArray | None = None
        #: Full gyro compensation matrix ``(I + M_g)^-1`` (in-process fusion with misalignment states).
        self.G_g: NDArray | None = None
        self.w_ib_b = np.zeros(3)
        self.counters = InsCounters()
        # (t, f_ib_b, w_ib_b, state): the measured samples and the state after each (None before
        # initialisation), ``buffer_length`` of them.
        self._history: History[tuple[float, NDArray, NDArray, NavState | None]] = History()

    @classmethod
    def from_params(cls, values: Mapping[str, Value], free: bool | None = None) -> InsComponent:
        """An INS configured by validated parameters (``ins.*``, ``imu.mounting_rpy``, IMU screening)."""
        return cls(
            float(values["ins.buffer_length"]),  # type: ignore[arg-type]
            bool(values["ins.free"]) if free is None else free,
            Mounting.from_rpy_deg(values["imu.mounting_rpy"]),  # type: ignore[arg-type]
            ImuGate.from_params(values),
            Limits.from_params(values),
        )

    @property
    def initialised(self) -> bool:
        """True once the first reset has arrived."""
        return self.nav is not None

    def on_imu(self, s: ImuSample) -> Odom | None:
        """Integrate one sample (IMU frame); returns the ``/ins/odom`` message, or None.

        Unusable samples (:class:`~insgps_ros.graph.inputs.ImuGate`) are dropped;
        time jumping back (a looped bag) clears the INS, which then waits for the
        fusion's next initialising reset. (The message of the newest state, when
        samples the gate held go on with this one.)
        """
        state = self.step(s)
        return None if state is None else nav_to_odom(state, self.w_ib_b)

    def step(self, s: ImuSample) -> NavState | None:
        """:meth:`on_imu` without the message: the new state (None before initialisation or if dropped)."""
        states = self._gated(s)
        return states[-1][0] if states else None

    def _gated(self, s: ImuSample) -> list[tuple[NavState, NDArray]]:
        """The gate's verdict on ``s`` acted on: the states made, with their rates (several on a release)."""
        verdict = self.gate.check(s)
        todo = self.gate.take_released() if verdict == RELEASE else [(s, verdict, 0)]
        made = []
        for x, v, _ in todo:
            state = self._accept(x, v)
            if state is not None:
                made.append((state, self.w_ib_b))
        return made

    def _accept(self, s: ImuSample, verdict: str) -> NavState | None:
        """The rest of :meth:`step` once the gate has judged ``s``."""
        if verdict == LOOP:
            self.nav = None
            self._history.clear()
            self.b_a, self.b_g = np.zeros(3), np.zeros(3)
            self.s_a = self.s_g = None
        elif verdict == HELD:
            return None
        elif verdict != OK:
            self.counters.dropped_samples += 1
            return None
        s = self._to_body(s)
        f, w = np.asarray(s.f_ib_b, float), np.asarray(s.w_ib_b, float)
        state = None
        if self.nav is not None and s.t > self.nav.t:
            state = self._step(self.nav, f, w, s.t)
            self.nav = state
        self._history.append(s.t, (s.t, f, w, state))
        self._history.trim(s.t - self.buffer_length)
        return state

    def step_block(self, samples: Sequence[ImuSample], arrays: SampleArrays | None = None) -> StateBlock:
        """:meth:`step` of many samples, integrated in one call (:func:`~insgps_ros.nav.strapdown.integrate`).

        The same screening, buffer and states as :meth:`step` one sample at a
        time; a free INS keeps no buffer once initialised (it ignores every
        later correction, so nothing would re-integrate it). With a mounting
        rotation the arrays are rotated at once. Before initialisation, or from
        a loop on, the samples go through :meth:`step` one by one.

        Parameters
        ----------
        samples : sequence of ImuSample
            In arrival order.
        arrays : SampleArrays, optional
            The same samples as arrays (:func:`sample_arrays`), if the caller has them.

        Returns
        -------
        StateBlock
            The states made (one per sample that produced one).
        """
        block = StateBlock([], [], [])
        n, i = len(samples), 0
        body: SampleArrays | None = None  # the arrays in the body frame
        while i < n:
            if self.nav is None or self.mounting is not self._checked_mounting:
                for state, w in self._gated(samples[i]):
                    block.add(i, state, w)
                i += 1
                continue
            if arrays is None:
                arrays = sample_arrays(samples)
            if body is None:
                body = self.mounting.apply_block(samples, arrays)[1]
            t = arrays.t
            # The samples the gate passes plainly, newer than the state: one integration.
            k = (
                self.gate.check_run(t[i:], arrays.finite[i:], arrays.f[i:], arrays.w[i:])
                if t[i] > self.nav.t
                else 0
            )
            if k:
                self._integrate_run(body, i, i + k, block)
                i += k
            if i < n:  # a sample the gate does not pass plainly (or not newer): as step() does
                for state, w in self._gated(samples[i]):  # (a host's samples may be made on access: once)
                    block.add(i, state, w)
                i += 1
        return block

    def _integrate_run(self, arrays: SampleArrays, a: int, b: int, block: StateBlock) -> None:
        """Samples ``a`` to ``b - 1`` (passed by the gate, newer than the state, body frame): integrated."""
        assert self.nav is not None
        ts = arrays.t[a:b].tolist()
        f, w = arrays.f[a:b], arrays.w[a:b]
        f_hat, w_hat = self._compensated(f, w)
        r, v, C = integrate(self.nav, ts, f_hat, w_hat)
        block.runs.append((list(range(a, b)), ts, r, v, C, w_hat))
        if not self.free:  # (a free INS ignores every later correction: nothing re-integrates it)
            self._history.extend(ts, Rows(_entry, ts, f, w, r, v, C))
        self.nav = NavState(ts[-1], r[-1], v[-1], C[-1])
        self.w_ib_b = w_hat[-1]
        self._history.trim(ts[-1] - self.buffer_length)

    def _to_body(self, s: ImuSample) -> ImuSample:
        """``self.mounting.apply(s)``, skipped for the identity (checked once per mounting: ~25 us)."""
        m = self.mounting
        if m is not self._checked_mounting:
            self._checked_mounting, self._rotate = m, not m.identity
        return m.apply(s) if self._rotate else s

    def _compensated(self, f: NDArray, w: NDArray) -> tuple[NDArray, NDArray]:
        """Measured specific force and rate (shape (3,) or (N, 3)) with the estimated errors removed.

        ``(x_meas - b) / (1 + s)`` per axis with scale-factor estimates (Groves eq.
        4.16 inverted), ``G_g (w_meas - b_g)`` with the full gyro compensation
        matrix, else ``x_meas - b``.
        """
        if self.s_a is None or self.s_g is None:
            return f - self.b_a, w - self.b_g
        f_hat = (f - self.b_a) / (1.0 + self.s_a)
        w_hat = (w - self.b_g) / (1.0 + self.s_g) if self.G_g is None else (w - self.b_g) @ self.G_g.T
        return f_hat, w_hat

    def _step(self, nav: NavState, f: NDArray, w: NDArray, t: float) -> NavState:
        f_hat, w_hat = self._compensated(f, w)
        self.w_ib_b = w_hat
        return mechanise(nav, f_hat, w_hat, t)

    def _refused(self, problem: str | None) -> bool:
        """True (and counted) if a correction has a ``problem`` (:mod:`~insgps_ros.graph.plausibility`)."""
        if problem is None:
            return False
        self.counters.invalid_corrections += 1
        self.last_problem = problem
        return True

    def on_reset(self, reset: Odom) -> bool:
        """Apply a corrected state stamped ``t_k``; returns False if it was ignored (or implausible)."""
        if self.free and self.initialised:
            return False
        if self.limits is not None and self._refused(odom_problem(reset, self.limits)):
            return False
        return self._reintegrate(odom_to_nav(reset))

    def on_bias(self, bias: ImuSample) -> bool:
        """Apply bias estimates valid from their stamp; returns False if ignored (or implausible)."""
        if self.free or (self.limits is not None and self._refused(correction_problem(bias, self.limits))):
            return False
        self.b_a = np.asarray(bias.f_ib_b, float).copy()
        self.b_g = np.asarray(bias.w_ib_b, float).copy()
        if self.nav is None:
            return True
        start = self._state_at(bias.t)
        return True if start is None else self._reintegrate(start)

    def on_scale(self, scale: ImuSample, reintegrate: bool = True) -> bool:
        """Apply scale-factor estimates (``/ins/imu_scale``: accelerometer in ``f_ib_b``, gyro in
        ``w_ib_b``, fractions) valid from their stamp; returns False if ignored.

        ``reintegrate=False`` only stores them (the bias and reset of the same
        correction, applied next, re-integrate).
        """
        if self.free or (
            self.limits is not None and self._refused(correction_problem(scale, self.limits, scale=True))
        ):
            return False
        self.s_a = np.asarray(scale.f_ib_b, float).copy()
        self.s_g = np.asarray(scale.w_ib_b, float).copy()
        if self.nav is None or not reintegrate:
            return True
        start = self._state_at(scale.t)
        return True if start is None else self._reintegrate(start)

    def _state_at(self, t: float) -> NavState | None:
        """The buffered state at stamp ``t``, if any."""
        for k, ts in enumerate(self._history.stamps_newest_first()):
            if abs(ts - t) <= STAMP_TOLERANCE:
                return self._history[-1 - k][3]
            if ts < t:
                break
        return None

    def _reintegrate(self, start: NavState) -> bool:
        """Replace the state at ``start.t`` and integrate every later buffered sample."""
        history = self._history
        if history and start.t < history.stamp(0) - STAMP_TOLERANCE and self.initialised:
            self.counters.stale_corrections += 1
            return False
        self.counters.corrections += 1
        # The buffer is in stamp order: from the newest back to the state replaced (not all of it).
        newer = replaced = 0
        for ts in history.stamps_newest_first():
            if ts > start.t + STAMP_TOLERANCE:
                newer += 1
            elif ts >= start.t - STAMP_TOLERANCE:
                replaced += 1
            else:
                break
        nav = start  # the state of the samples at start.t, then of each later one integrated
        for k, (ts, f, w, _) in enumerate(history.pop_newest(newer + replaced)):
            if k >= replaced:
                nav = self._step(nav, f, w, ts)
            history.append(ts, (ts, f, w, nav))
        self.nav = nav
        return True


def _entry(
    t: float, f: NDArray, w: NDArray, r_e: NDArray, v_e: NDArray, C_b_e: NDArray
) -> tuple[float, NDArray, NDArray, NavState]:
    """An entry of the INS history: stamp (s), measured f (m/s^2) and w (rad/s), the state after it."""
    return t, f, w, NavState(t, r_e, v_e, C_b_e)
