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

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.frames import nav_to_odom, odom_to_nav
from insgps_ros.graph.inputs import LOOP, OK, ImuGate, Mounting
from insgps_ros.graph.msgs import ImuSample, Odom
from insgps_ros.graph.params import Value
from insgps_ros.nav.strapdown import NavState, mechanise

#: Stamps closer than this are the same instant, s (float stamps near Unix time resolve ~0.24 us).
STAMP_TOLERANCE = 1e-6


@dataclass
class InsCounters:
    """What the INS dropped or could not apply, for diagnostics."""

    dropped_samples: int = 0
    stale_corrections: int = 0
    corrections: int = 0


class InsComponent:
    """Strapdown INS with a replay buffer.

    Parameters
    ----------
    buffer_length : float
        IMU history kept for re-integration, s.
    free : bool
        Ignore every correction after the initialising reset.
    """

    def __init__(
        self,
        buffer_length: float = 5.0,
        free: bool = False,
        mounting: Mounting | None = None,
        gate: ImuGate | None = None,
    ) -> None:
        self.buffer_length = buffer_length
        self.free = free
        self.mounting = mounting or Mounting(np.eye(3))
        self.gate = gate or ImuGate()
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
        # (t, f_ib_b, w_ib_b) measured samples, and the state after each (None before initialisation).
        self._samples: deque[tuple[float, NDArray, NDArray]] = deque()
        self._states: deque[NavState | None] = deque()

    @classmethod
    def from_params(cls, values: Mapping[str, Value], free: bool | None = None) -> InsComponent:
        """An INS configured by validated parameters (``ins.*``, ``imu.mounting_rpy``, IMU screening)."""
        return cls(
            float(values["ins.buffer_length"]),  # type: ignore[arg-type]
            bool(values["ins.free"]) if free is None else free,
            Mounting.from_rpy_deg(values["imu.mounting_rpy"]),  # type: ignore[arg-type]
            ImuGate(float(values["imu.loop_threshold"]), float(values["imu.gap_warning"])),  # type: ignore[arg-type]
        )

    @property
    def initialised(self) -> bool:
        """True once the first reset has arrived."""
        return self.nav is not None

    def on_imu(self, s: ImuSample) -> Odom | None:
        """Integrate one sample (IMU frame); returns the ``/ins/odom`` message, or None.

        Unusable samples (:class:`~insgps_ros.graph.inputs.ImuGate`) are dropped;
        time jumping back (a looped bag) clears the INS, which then waits for the
        fusion's next initialising reset.
        """
        verdict = self.gate.check(s)
        if verdict == LOOP:
            self.nav = None
            self._samples.clear()
            self._states.clear()
            self.b_a, self.b_g = np.zeros(3), np.zeros(3)
            self.s_a = self.s_g = None
        elif verdict != OK:
            self.counters.dropped_samples += 1
            return None
        s = self._to_body(s)
        f, w = np.asarray(s.f_ib_b, float), np.asarray(s.w_ib_b, float)
        state = None
        if self.nav is not None and s.t > self.nav.t:
            state = self._step(self.nav, f, w, s.t)
            self.nav = state
        self._samples.append((s.t, f, w))
        self._states.append(state)
        while self._samples and self._samples[0][0] < s.t - self.buffer_length:
            self._samples.popleft()
            self._states.popleft()
        return None if state is None else nav_to_odom(state, self.w_ib_b)

    def _to_body(self, s: ImuSample) -> ImuSample:
        """``self.mounting.apply(s)``, skipped for the identity (checked once per mounting: ~25 us)."""
        m = self.mounting
        if m is not self._checked_mounting:
            self._checked_mounting, self._rotate = m, not m.identity
        return m.apply(s) if self._rotate else s

    def _step(self, nav: NavState, f: NDArray, w: NDArray, t: float) -> NavState:
        if self.s_a is None or self.s_g is None:
            w_hat = w - self.b_g
            self.w_ib_b = w_hat
            return mechanise(nav, f - self.b_a, w_hat, t)
        # With scale-factor estimates: (x_meas - b) / (1 + s) per axis (Groves eq. 4.16 inverted).
        w_hat = (w - self.b_g) / (1.0 + self.s_g) if self.G_g is None else self.G_g @ (w - self.b_g)
        self.w_ib_b = w_hat
        return mechanise(nav, (f - self.b_a) / (1.0 + self.s_a), w_hat, t)

    def on_reset(self, reset: Odom) -> bool:
        """Apply a corrected state stamped ``t_k``; returns False if it was ignored."""
        if self.free and self.initialised:
            return False
        return self._reintegrate(odom_to_nav(reset))

    def on_bias(self, bias: ImuSample) -> bool:
        """Apply bias estimates valid from their stamp; returns False if ignored."""
        if self.free:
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
        if self.free:
            return False
        self.s_a = np.asarray(scale.f_ib_b, float).copy()
        self.s_g = np.asarray(scale.w_ib_b, float).copy()
        if self.nav is None or not reintegrate:
            return True
        start = self._state_at(scale.t)
        return True if start is None else self._reintegrate(start)

    def _state_at(self, t: float) -> NavState | None:
        """The buffered state at stamp ``t``, if any."""
        for (ts, _, _), state in zip(reversed(self._samples), reversed(self._states), strict=True):
            if abs(ts - t) <= STAMP_TOLERANCE:
                return state
            if ts < t:
                break
        return None

    def _reintegrate(self, start: NavState) -> bool:
        """Replace the state at ``start.t`` and integrate every later buffered sample."""
        if self._samples and start.t < self._samples[0][0] - STAMP_TOLERANCE and self.initialised:
            self.counters.stale_corrections += 1
            return False
        self.counters.corrections += 1
        nav = start
        for i, (ts, f, w) in enumerate(self._samples):
            if ts <= start.t + STAMP_TOLERANCE:
                if abs(ts - start.t) <= STAMP_TOLERANCE:
                    self._states[i] = start
                continue
            nav = self._step(nav, f, w, ts)
            self._states[i] = nav
        self.nav = nav
        return True
