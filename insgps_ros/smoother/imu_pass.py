"""The IMU-rate pass of the smoother: the smoothed solution at every IMU sample.

:func:`smoothed_states` re-integrates the IMU (:mod:`insgps_ros.nav.strapdown`,
compensated with the smoothed biases and scale factors) from each smoothed
epoch state of :func:`~insgps_ros.smoother.rts.rts_backward` to the next,
removes the smoothed process noise ``s(t) - A s~_k`` from it, spreads the
residual closure at the next epoch linearly in time, and gives the smoothed
covariance ``P^s(t)`` of ``[dr, dv, psi]`` at every sample: one
:class:`SmoothedState` per sample, ECEF (:mod:`insgps_ros.smoother`, "Between
epochs (IMU rate)").
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.ins import STAMP_TOLERANCE
from insgps_ros.graph.types import ImuSample
from insgps_ros.nav.ekf import ErrorStateEKF, correct_nav
from insgps_ros.nav.error_model import BA, BG, N_INS_STATES, gyro_compensation
from insgps_ros.nav.imu_model import compensate
from insgps_ros.nav.loosely_coupled import FilterConfig
from insgps_ros.nav.rotation import dcm_to_rotvec, rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState, integrate, mechanise
from insgps_ros.smoother.layout import Tri, gm_states, has_scale_states, scale_states
from insgps_ros.smoother.rts import gain, smoothed_cov, x_tilde

__all__ = ["SmoothedState", "smoothed_states"]

_TOL = STAMP_TOLERANCE
_N_NAV = 9  # [dr, dv, psi]: the part of the covariance the outputs carry


@dataclass
class SmoothedState:
    """The smoothed solution at one IMU sample.

    Attributes
    ----------
    t : float
        Stamp, s.
    nav : NavState
        Smoothed position, velocity and attitude (ECEF).
    b_a, b_g : ndarray, shape (3,)
        Smoothed accelerometer (m/s^2) and gyro (rad/s) biases.
    w_ib_b : ndarray, shape (3,)
        Bias-corrected angular rate of the sample, rad/s.
    P : ndarray, shape (9, 9)
        Smoothed covariance of ``[dr_e, dv_e, psi_e]``.
    """

    t: float
    nav: NavState
    b_a: NDArray
    b_g: NDArray
    w_ib_b: NDArray
    P: NDArray


class _Samples:
    """The re-integrated samples of one interval, as growable float arrays (152 bytes per sample)."""

    def __init__(self) -> None:
        self.n = 0
        self.t = np.empty(256)
        self.x = np.empty((256, 18))  # r, v, C (row-major), raw angular rate

    def extend(self, t: NDArray, r_e: NDArray, v_e: NDArray, C_b_e: NDArray, w_raw: NDArray) -> None:
        """Append states given as arrays: t (N,), r_e (N, 3), v_e (N, 3), C_b_e (N, 3, 3), raw rate (N, 3)."""
        n, m = self.n, len(t)
        while n + m > len(self.t):
            self.t = np.concatenate([self.t, np.empty(len(self.t))])
            self.x = np.concatenate([self.x, np.empty((len(self.x), 18))])
        self.t[n : n + m] = t
        x = self.x[n : n + m]
        x[:, 0:3], x[:, 3:6], x[:, 6:15], x[:, 15:18] = r_e, v_e, C_b_e.reshape(-1, 9), w_raw
        self.n = n + m

    def nav(self, i: int) -> NavState:
        row = self.x[i]
        return NavState(float(self.t[i]), row[0:3].copy(), row[3:6].copy(), row[6:15].reshape(3, 3).copy())

    def clear(self) -> None:
        self.n = 0


class _Pass:
    """State of the IMU-rate pass (see :func:`smoothed_states`)."""

    def __init__(self, records: NDArray, smoothed: NDArray, config: FilterConfig) -> None:
        self.R, self.S = records, smoothed
        self.N = len(records)
        self.n = records.dtype["x_plus"].shape[0]
        self.tri = Tri(self.n)
        self.ekf = ErrorStateEKF(
            config.noise,
            np.zeros(N_INS_STATES),
            config.gnss_process,
            np.array(records[0]["r"]),
            config.propagation_interval,
            config.error_states,
        )
        if self.ekf.n != self.n:
            raise ValueError(f"epochs have {self.n} error states, the filter configuration {self.ekf.n}")
        self.t = np.array(records["t"])
        self._linked = np.array(smoothed["linked"])
        self.samples = _Samples()
        #: The interval's samples not integrated yet, raw ``(t, f_ib_b, w_ib_b)`` (:meth:`_integrate`).
        self._pending: list[tuple[float, NDArray, NDArray]] = []
        self.k = -1
        self.nav: NavState | None = None  # latest re-integrated state
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)
        self.n_gm = gm_states(records.dtype)
        self.scale = has_scale_states(self.n - self.n_gm)
        self.s_a: NDArray | None = None  # smoothed scale-factor estimates of the interval (fractions)
        self.s_g: NDArray | None = None
        self.G_g: NDArray | None = None  # gyro compensation matrix with misalignment states
        # Smoothed correction and covariance at the propagation nodes of the current interval.
        self._nodes: list[tuple[float, NDArray, NDArray]] = []  # (t, s(t) - A s~_k, P^s(t)[:9, :9])
        self._phi_ref: NDArray | None = None
        self._interval: tuple[NDArray, ...] = ()  # what the nodes need of epochs k and k+1
        self.stats: dict[str, float] = {}

    def linked(self, k: int) -> bool:
        """True if epoch ``k + 1`` follows from epoch ``k`` (smoothed together,
        :func:`~insgps_ros.smoother.rts.rts_backward`)."""
        return k + 1 < self.N and bool(self._linked[k])

    def collapse(self, k: int) -> int:
        """The last of the epochs at the same stamp as ``k`` (two fixes fused at one sample)."""
        while self.linked(k) and self.t[k + 1] <= self.t[k] + _TOL:
            k += 1
        return k

    def epoch_state(self, k: int) -> tuple[NavState, NDArray, NDArray, NDArray]:
        """Smoothed nav, biases and full covariance at epoch ``k``."""
        rec, sm = self.R[k], self.S[k]
        x, s = np.array(rec["x_plus"]), np.array(sm["s"])
        nav = NavState(float(rec["t"]), np.array(rec["r"]), np.array(rec["v"]), np.array(rec["C"]))
        nav_plus = correct_nav(nav, x)  # the forward filter's corrected nominal
        GA, GG = self.ekf.GA, self.ekf.GG  # (empty without Gauss-Markov bias states)
        b_a = np.array(rec["b_a"]) - x[BA] - (x[GA] if self.n_gm else 0.0)
        b_g = np.array(rec["b_g"]) - x[BG] - (x[GG] if self.n_gm else 0.0)
        d_a = s[BA] + (s[GA] if self.n_gm else 0.0)
        d_g = s[BG] + (s[GG] if self.n_gm else 0.0)
        return correct_nav(nav_plus, s), b_a - d_a, b_g - d_g, self.tri.unpack(sm["P"])

    def epoch_scale(self, k: int) -> tuple[NDArray | None, NDArray | None]:
        """Smoothed scale-factor estimates at epoch ``k`` (fractions), None without the states."""
        if not self.scale:
            return None, None
        rec, sm = self.R[k], self.S[k]
        x, s = np.array(rec["x_plus"]), np.array(sm["s"])
        SA, SG, MG = self.ekf.SA, self.ekf.SG, self.ekf.MG
        s_g = np.array(rec["s_g"]) - x[SG] - s[SG]
        self.G_g = None
        if scale_states(self.n - self.n_gm) == 12:
            self.G_g = gyro_compensation(s_g, np.array(rec["m_g"]) - x[MG] - s[MG])
        return np.array(rec["s_a"]) - x[SA] - s[SA], s_g

    def start(self, k: int, w_raw: NDArray) -> SmoothedState:
        """Begin the interval after epoch ``k``; returns the epoch's own output."""
        self.k = k
        self.s_a, self.s_g = self.epoch_scale(k)
        nav, b_a, b_g, P = self.epoch_state(k)
        self.nav, self.b_a, self.b_g = nav, b_a, b_g
        ekf = self.ekf
        ekf.flush()  # nothing pending: the forward filter flushed at this epoch too
        ekf.P = np.array(self.tri.unpack(self.R[k]["P_plus"]))
        ekf.x = np.zeros(self.n)
        ekf.Phi_since = np.eye(self.n)
        self._phi_ref = ekf.Phi_since
        self.samples.clear()
        self._pending.clear()
        self._nodes = [(float(self.t[k]), np.zeros(self.n), P[:_N_NAV, :_N_NAV].copy())]
        if self.linked(k):
            tri, nxt = self.tri, self.R[k + 1]
            self._interval = (
                np.array(nxt["Phi"]),
                tri.unpack(nxt["P_minus"]),
                tri.unpack(self.S[k + 1]["P"]),
                np.array(self.S[k]["d_next"]),
                # s~_k - x~_k = C_k d_next
                np.array(self.S[k]["s"]) - x_tilde(self.R[k]["x_plus"], self.n_gm),
            )
        return SmoothedState(nav.t, nav, b_a, b_g, w_raw - b_g, P[:_N_NAV, :_N_NAV].copy())

    @property
    def tail(self) -> bool:
        """True after the last epoch of a segment: the forward solution is reproduced."""
        return not self.linked(self.k)

    def step(self, s: ImuSample) -> SmoothedState | None:
        """Integrate one sample and return its output in the tail; inside an interval, buffer it
        (:meth:`finish` integrates the interval at once)."""
        assert self.nav is not None
        if not self.tail:
            self._pending.append((s.t, s.f_ib_b, s.w_ib_b))
            return None
        f = compensate(np.asarray(s.f_ib_b, float), self.b_a, self.s_a)
        w_raw = np.asarray(s.w_ib_b, float)
        w = compensate(w_raw, self.b_g, self.s_g) if self.G_g is None else self.G_g @ (w_raw - self.b_g)
        self.ekf.predict(self.nav, f, s.t - self.nav.t, w)
        self.nav = mechanise(self.nav, f, w, s.t)
        P = self.ekf.P[:_N_NAV, :_N_NAV].copy()
        return SmoothedState(s.t, self.nav, self.b_a, self.b_g, w, P)

    def _integrate(self) -> None:
        """The buffered samples of the interval: integrated in one call, the covariance propagated
        with them (a :meth:`~ErrorStateEKF.predict_many` per propagation interval: the smoothed
        correction and covariance at each propagation, :meth:`_node_if_flushed`)."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        assert self.nav is not None
        nav, ekf = self.nav, self.ekf
        t = np.array([x[0] for x in pending])
        f_raw = np.array([x[1] for x in pending], float)
        w_raw = np.array([x[2] for x in pending], float)
        f = compensate(f_raw, self.b_a, self.s_a)
        w = compensate(w_raw, self.b_g, self.s_g) if self.G_g is None else (w_raw - self.b_g) @ self.G_g.T
        r, v, C = integrate(nav, t, f, w)
        C_prev = np.concatenate([nav.C_b_e[None], C[:-1]])
        r_prev = np.concatenate([nav.r_e[None], r[:-1]])
        tau = np.diff(t, prepend=nav.t).tolist()
        # The samples that close a propagation interval (as predict_many counts: from the epoch, whose
        # flush left nothing accumulated).
        ends, acc = [], 0.0
        for j, tj in enumerate(tau):
            acc += tj
            if acc >= ekf.propagation_interval:
                ends.append(j + 1)
                acc = 0.0
        a = 0
        for b in [*ends, len(t)]:
            if b > a:
                ekf.predict_many(C_prev[a:b], r_prev[a:b], f[a:b], tau[a:b], w[a:b])
                self.samples.extend(t[a:b], r[a:b], v[a:b], C[a:b], w_raw[a:b])
                self._node_if_flushed()
            a = b
        self.nav = NavState(float(t[-1]), r[-1], v[-1], C[-1])

    def _node_if_flushed(self) -> None:
        """After a propagation of the covariance: the smoothed correction and covariance there."""
        ekf = self.ekf
        if ekf.Phi_since is self._phi_ref:
            return
        self._phi_ref = A = ekf.Phi_since
        Pp = ekf.P
        Phi, P_minus, P_s_next, d_next, ds = self._interval
        B = np.linalg.solve(A.T, Phi.T).T  # Phi(t_{k+1}, t)
        C = gain(P_minus, B, Pp)  # C(t) = Pp B^T (P_{k+1}^-)^-1
        P_s = smoothed_cov(Pp, B, C, P_minus, P_s_next)  # P^s(t) = Pp + C (P^s_{k+1} - P_{k+1}^-) C^T
        t = float(self.samples.t[self.samples.n - 1])
        self._nodes.append((t, C @ d_next - A @ ds, P_s[:_N_NAV, :_N_NAV]))

    def finish(self) -> Iterator[SmoothedState]:
        """The last buffered sample is at epoch ``k + 1``: emit the interval, start the next one."""
        self._integrate()
        self.ekf.flush()  # as the forward filter before its update at t_{k+1}
        self._node_if_flushed()
        k, m = self.k, self.samples.n
        # Nodes: the epoch itself, then every propagation of the interval (the last at t_{k+1}).
        t_nodes = np.array([t for t, _, _ in self._nodes])
        d_nodes = np.array([d for _, d, _ in self._nodes])
        P_nodes = np.array([P for _, _, P in self._nodes])
        # Residual closure at epoch k+1, spread linearly in time.
        end_nav = self.samples.nav(m - 1)
        target, _, _, _ = self.epoch_state(self.collapse(k + 1))
        closure = np.concatenate(
            [
                end_nav.r_e - target.r_e,
                end_nav.v_e - target.v_e,
                dcm_to_rotvec(end_nav.C_b_e @ target.C_b_e.T),
            ]
        )
        rho = closure - d_nodes[-1][:_N_NAV]
        st = self.stats
        st["intervals"] = st.get("intervals", 0) + 1
        for key, value in (("closure_m", closure[:3]), ("residual_m", rho[:3]), ("residual_m_s", rho[3:6])):
            st[key] = max(st.get(key, 0.0), float(np.linalg.norm(value)))
        t0, t1 = self.t[k], self.t[k + 1]
        span = max(t1 - t0, 1e-12)
        ts = self.samples.t[: m - 1]
        j = np.clip(np.searchsorted(t_nodes, ts, side="right") - 1, 0, len(t_nodes) - 2)
        wgt = ((ts - t_nodes[j]) / np.maximum(t_nodes[j + 1] - t_nodes[j], 1e-12))[:, None]
        d_samples = (1.0 - wgt) * d_nodes[j] + wgt * d_nodes[j + 1]
        P_samples = (1.0 - wgt[:, :, None]) * P_nodes[j] + wgt[:, :, None] * P_nodes[j + 1]
        alpha = ((ts - t0) / span)[:, None]
        corr = d_samples[:, :_N_NAV] + alpha * rho
        if m > 1:
            # correct_nav of every sample at once: r - dr, v - dv, exp(-[psi x]) C.
            x = self.samples.x[: m - 1]
            r, v = x[:, 0:3] - corr[:, 0:3], x[:, 3:6] - corr[:, 3:6]
            C = rotvec_to_dcm(-corr[:, 6:9]) @ x[:, 6:15].reshape(-1, 3, 3)
            b_a = self.b_a - d_samples[:, BA]
            b_g = self.b_g - d_samples[:, BG]
            if self.n_gm:
                b_a = b_a - d_samples[:, self.ekf.GA]
                b_g = b_g - d_samples[:, self.ekf.GG]
            w = x[:, 15:18] - b_g
            for i in range(m - 1):
                nav = NavState(float(ts[i]), r[i], v[i], C[i])
                yield SmoothedState(float(ts[i]), nav, b_a[i], b_g[i], w[i], P_samples[i])
        w_raw = self.samples.x[m - 1, 15:18].copy()
        yield self.start(self.collapse(k + 1), w_raw)

    def abandon(self) -> Iterator[SmoothedState]:
        """The samples ended inside an interval: emit what is buffered, unsmoothed beyond the epoch."""
        self._integrate()
        for i in range(self.samples.n):
            nav = self.samples.nav(i)
            P = self.ekf.P[:_N_NAV, :_N_NAV].copy()
            yield SmoothedState(nav.t, nav, self.b_a, self.b_g, self.samples.x[i, 15:18] - self.b_g, P)
        self.samples.clear()


def smoothed_states(
    records: NDArray,
    smoothed: NDArray,
    config: FilterConfig,
    samples: Iterable[ImuSample | None],
    stats: dict[str, float] | None = None,
) -> Iterator[SmoothedState]:
    """The smoothed solution at every IMU sample from the first epoch on (:mod:`insgps_ros.smoother`,
    "Between epochs").

    Parameters
    ----------
    records : ndarray of :func:`~insgps_ros.smoother.layout.record_dtype`
        Forward epochs (:meth:`~insgps_ros.smoother.store.EpochStore.records`).
    smoothed : ndarray of :func:`~insgps_ros.smoother.layout.smoothed_dtype`
        Their backward pass (:func:`~insgps_ros.smoother.rts.rts_backward`).
    config : FilterConfig
        The forward filter's configuration (IMU noise, GNSS error process,
        propagation interval).
    samples : iterable of ImuSample or None
        The IMU samples the forward filter used, in order, in the body frame,
        screened (no duplicate or backward stamps); ``None`` marks a restart of
        the forward filter (a loop in the bag).
    stats : dict, optional
        Filled as the pass goes: ``intervals`` smoothed between two epochs, the
        largest closure error of the re-integration at an epoch (``closure_m``,
        position) and what was left of it after the smoothed process noise and
        spread linearly (``residual_m``, ``residual_m_s``).

    Yields
    ------
    SmoothedState
        One per sample from the first epoch on; none before an epoch.
    """
    if len(records) == 0:
        return
    p = _Pass(records, smoothed, config)
    if stats is not None:
        p.stats = stats
    nxt = 0  # the epoch the pass waits for (before it has started, or after a restart)
    waiting = True
    for s in samples:
        if s is None:  # the forward filter restarted: carry on at the first epoch after this point
            if not waiting:
                yield from p.abandon()
                nxt = p.k + 1
                while nxt < p.N and p.t[nxt] > p.t[nxt - 1] - _TOL:  # the restarted run's first epoch
                    nxt += 1
                waiting = True
            continue
        if waiting:
            if nxt >= p.N or s.t < p.t[nxt] - _TOL:
                continue
            waiting = False
            k = p.collapse(nxt)
            at_epoch = abs(s.t - p.t[k]) <= _TOL
            yield p.start(k, np.asarray(s.w_ib_b, float) if at_epoch else np.zeros(3))
            if at_epoch:
                continue
        if s.t <= p.t[p.k] + _TOL:
            continue
        k = p.k
        if p.tail and k + 1 < p.N and s.t >= p.t[k + 1] - _TOL:
            # The next epoch starts a new segment (re-initialisation): jump to it.
            yield p.start(p.collapse(k + 1), np.asarray(s.w_ib_b, float))
            continue
        out = p.step(s)
        if out is not None:
            yield out
        elif s.t >= p.t[k + 1] - _TOL:
            yield from p.finish()
    if not waiting and not p.tail:
        yield from p.abandon()
