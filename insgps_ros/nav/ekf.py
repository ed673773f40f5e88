"""Loosely coupled INS/GNSS error-state Kalman filter in ECEF: the filter (paper eq. 11-19; Groves ch. 14).

:class:`ErrorStateEKF` carries the error state and its covariance (the state and
its system model ``F``, ``Phi``, ``Q``: :mod:`insgps_ros.nav.error_model`,
Groves section 14.2). It propagates the covariance (:meth:`ErrorStateEKF.predict`,
Groves eq. 3.14-3.15), adds the error of bridging IMU gaps
(:meth:`ErrorStateEKF.add_imu_gap`), and updates with a measurement ``z``, ``H``
(:mod:`insgps_ros.nav.measurements`) in the Joseph form
(:meth:`ErrorStateEKF.update`, Groves eq. 3.21-3.25: ``K`` gain, ``P``
covariance) behind a chi-square innovation gate (:mod:`insgps_ros.nav.chi2`).

The filter is closed-loop (paper fig. 3): after every measurement update the
INS-error states are fed back into the navigation solution and the IMU bias
estimates (:meth:`ErrorStateEKF.correct`, :func:`correct_nav`; Groves eq.
14.7-14.10) and reset to zero, so only the covariance is propagated between
updates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.chi2 import chi2_threshold
from insgps_ros.nav.earth import C_n_e, ecef_to_geodetic, gravity_gradient_ecef
from insgps_ros.nav.error_model import (
    BA,
    BG,
    DR,
    DV,
    EPS,
    F_CONSTANT,
    MISALIGNMENT,
    N_INS_STATES,
    PSI,
    GnssErrorProcess,
    bias_instability_density,
    ins_noise_density,
    scale_factor_coupling,
)
from insgps_ros.nav.imu_gaps import MotionHistory, gap_covariance
from insgps_ros.nav.imu_model import ImuErrorStates, ImuNoise
from insgps_ros.nav.rotation import rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState

_I3 = np.eye(3)


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement update.

    Attributes
    ----------
    innovation : ndarray
        ``z - H x`` before the update, measurement units.
    S : ndarray
        Innovation covariance.
    nis : float
        Normalised innovation squared ``y^T S^-1 y``.
    accepted : bool
        False if the chi-square gate rejected the measurement.
    """

    innovation: NDArray
    S: NDArray
    nis: float
    accepted: bool




def correct_nav(nav: NavState, dx: NDArray) -> NavState:
    """Remove the INS errors ``dx[:9] = [dr, dv, psi]`` from a solution (Groves eq. 14.7-14.8).

    ``r = r_hat - dr``, ``v = v_hat - dv``, ``C = exp(-[psi x]) C_hat``.
    """
    return NavState(nav.t, nav.r_e - dx[DR], nav.v_e - dx[DV], rotvec_to_dcm(-dx[PSI]) @ nav.C_b_e)


class ErrorStateEKF:
    """Closed-loop error-state EKF for loosely coupled INS/GNSS (paper eq. 11-19).

    Naming after Groves: ``F`` system matrix, ``Phi`` transition matrix, ``Q``
    process noise, ``H`` measurement matrix, ``K`` gain, ``P`` covariance.

    Parameters
    ----------
    noise : ImuNoise
        IMU noise densities and turn-on bias sigmas.
    P0 : array_like, shape (15, 15) or (15,)
        Initial covariance of the INS errors (a vector is the diagonal).
    gnss_process : GnssErrorProcess, optional
        Model of the correlated GNSS error; adds three states.
    r_e : array_like, shape (3,), optional
        Approximate ECEF position, m, used to orient the GNSS error in ENU.
    propagation_interval : float
        s between covariance propagations (0: every sample).
    error_states : ImuErrorStates, optional
        Scale-factor states (six more, after the others) and the Gauss-Markov
        bias instability carried in the bias process noise.

    Attributes
    ----------
    x : ndarray, shape (n,)
        Error-state estimate. The INS part is zero between updates.
    P : ndarray, shape (n, n)
        Error-state covariance.
    """

    def __init__(
        self,
        noise: ImuNoise,
        P0: ArrayLike,
        gnss_process: GnssErrorProcess | None = None,
        r_e: ArrayLike | None = None,
        propagation_interval: float = 0.0,
        error_states: ImuErrorStates | None = None,
    ) -> None:
        P0 = np.asarray(P0, dtype=float)
        P0 = np.diag(P0) if P0.ndim == 1 else P0
        self.gnss_process = gnss_process
        self.error_states = es = error_states or ImuErrorStates()
        n_base = N_INS_STATES + (3 if gnss_process else 0)
        self.n_scale = es.n_scale_states
        self.n_gm = es.n_bias_states
        self.n = n_base + self.n_scale + self.n_gm
        #: Slices of the accelerometer and gyro scale-factor states (empty without them).
        self.SA = slice(n_base, n_base + 3 if self.n_scale else n_base)
        self.SG = slice(self.SA.stop, self.SA.stop + 3 if self.n_scale else n_base)
        #: Slice of the gyro misalignment states (off-diagonal of the gyro matrix,
        #: :data:`~insgps_ros.nav.error_model.MISALIGNMENT`).
        self.MG = slice(self.SG.stop, self.n - self.n_gm)
        #: Slices of the Gauss-Markov bias states (accelerometer, gyro; empty without them):
        #: the bias error is ``x[BA] + x[GA]`` (``x[BG] + x[GG]``).
        self.GA = slice(self.MG.stop, self.MG.stop + (3 if self.n_gm else 0))
        self.GG = slice(self.GA.stop, self.n)
        self.x = np.zeros(self.n)
        self.P = np.zeros((self.n, self.n))
        m = min(len(P0), self.n)
        self.P[:m, :m] = P0[:m, :m]
        if self.n_scale and len(P0) < self.n:
            self.P[self.SA, self.SA] = es.accelerometer_scale_sigma**2 * _I3
            self.P[self.SG, self.SG] = es.gyroscope_scale_sigma**2 * _I3
            if self.n_scale == 12:
                self.P[self.MG, self.MG] = es.gyroscope_misalignment_sigma**2 * np.eye(6)
        self._Q_c = np.zeros((self.n, self.n))
        Q_ins = ins_noise_density(noise)
        self._Q_c[:N_INS_STATES, :N_INS_STATES] = Q_ins if self.n_gm else bias_instability_density(Q_ins, es)
        #: Gauss-Markov bias states: steady-state variance and correlation time, per sensor.
        self._gm: tuple[tuple[slice, float, float], ...] = ()
        if self.n_gm:
            self._gm = (
                (self.GA, es.accelerometer_bias_instability**2, es.accelerometer_bias_correlation_time),
                (self.GG, es.gyroscope_bias_instability**2, es.gyroscope_bias_correlation_time),
            )
            for sl, var, T in self._gm:
                if math.isfinite(T) and T > 0.0:
                    self.P[sl, sl] = var * _I3
                    self._Q_c[sl, sl] = 2.0 * var / T * _I3
        self._gnss_var_e = np.zeros((3, 3))
        if gnss_process:
            lat, lon, _ = ecef_to_geodetic(np.zeros(3) if r_e is None else np.asarray(r_e, float))
            C = C_n_e(lat, lon)
            self._gnss_var_e = C @ np.diag(np.square(gnss_process.sigma_enu)) @ C.T
            self.P[EPS, EPS] = self._gnss_var_e
        self.propagation_interval = propagation_interval
        #: Transition matrix of the error state since the last :meth:`update` (or :meth:`reset_transition`).
        self.Phi_since = np.eye(self.n)
        self._acc_tau = 0.0
        self._acc_C = np.zeros((3, 3))
        self._acc_f_e = np.zeros(3)
        self._acc_r_e = np.zeros(3)
        self._acc_Cf = np.zeros((3, 3))  # sum of tau C diag(f_b), tau C diag(w_b): scale-factor columns
        self._acc_Cw = np.zeros((3, 3))
        self._acc_Cm = np.zeros((3, 6))  # sum of tau C[:, i] w_j over the misalignment elements (i, j)
        self._acc_C0: NDArray | None = None  # attitude at the start of the accumulated interval
        self._prev_C0: NDArray | None = None
        self._prev_tau = 0.0
        self._prev_f_e = np.zeros(3)
        #: System matrix of the last propagation (``F`` at the IMU gaps).
        self.F = np.zeros((N_INS_STATES, N_INS_STATES))
        #: Recent motion, for the covariance of IMU gaps (:meth:`add_imu_gap`).
        self.motion = MotionHistory()

    def predict(self, nav: NavState, f_ib_b: NDArray, tau: float, w_ib_b: NDArray | None = None) -> None:
        """Time update over ``tau`` seconds (paper eq. 11-13; Groves eq. 3.14-3.15).

        With ``propagation_interval > 0`` the covariance is propagated once per
        interval rather than every sample: ``F`` is built from the attitude and
        the ECEF specific force averaged over the interval, and ``Phi`` covers
        the whole interval (second order). ``P`` then lags the INS by less than
        one interval; :meth:`update` and :meth:`flush` bring it up to date.

        Parameters
        ----------
        nav : NavState
            INS solution at the start of the interval.
        f_ib_b : ndarray, shape (3,)
            Bias-corrected mean specific force over the interval, m/s^2.
        tau : float
            Interval, s.
        w_ib_b : ndarray, shape (3,), optional
            Compensated mean angular rate, rad/s (needed with scale-factor states only).
        """
        w = None if w_ib_b is None else np.asarray(w_ib_b, float)[None]
        self.predict_many(nav.C_b_e[None], nav.r_e[None], np.asarray(f_ib_b, float)[None], [tau], w)

    def predict_many(
        self,
        C_b_e: NDArray,
        r_e: NDArray,
        f_ib_b: NDArray,
        tau: list[float],
        w_ib_b: NDArray | None = None,
    ) -> list[tuple[int, NDArray]]:
        """:meth:`predict` of ``N`` consecutive samples at once.

        Parameters
        ----------
        C_b_e : ndarray, shape (N, 3, 3)
            Attitude at the start of each sample's interval.
        r_e : ndarray, shape (N, 3)
            ECEF position at the start of each interval, m.
        f_ib_b : ndarray, shape (N, 3)
            Bias-corrected mean specific force over each interval, body frame, m/s^2.
        tau : list of float
            The intervals, s.
        w_ib_b : ndarray, shape (N, 3), optional
            Compensated mean angular rates, rad/s (scale-factor states only).

        Returns
        -------
        list of (int, ndarray)
            After each covariance propagation: the sample it followed, and
            :attr:`P` then (the array object; later propagations make new ones).
        """
        out: list[tuple[int, NDArray]] = []
        interval = self.propagation_interval
        acc = self._acc_tau
        ends: list[int] = []  # the samples that close a propagation interval, and its length
        lengths: list[float] = []
        for j, tj in enumerate(tau):
            acc += tj
            if acc >= interval:
                ends.append(j)
                lengths.append(acc)
                acc = 0.0
        a = 0
        if ends:
            # The interval means of every closed interval at once (the first one adds what came before).
            b = ends[-1] + 1
            starts = [0, *(e + 1 for e in ends[:-1])]
            spans = list(zip(starts, ends, strict=True))
            tC = np.asarray(tau[:b], float)[:, None, None] * C_b_e[:b]

            def sums(x: NDArray, before: NDArray) -> NDArray:
                # (in sample order, as _accumulate's: np.add.reduceat adds in another)
                out = np.array([x[i : j + 1].sum(axis=0) for i, j in spans])
                out[0] = before + out[0]
                return out

            C_sum = sums(tC, self._acc_C)
            f_sum = sums((tC @ f_ib_b[:b, :, None])[:, :, 0], self._acc_f_e)
            C0 = [C_b_e[0] if self._acc_C0 is None else self._acc_C0, *(C_b_e[k] for k in starts[1:])]
            T = np.array(lengths)
            extra = None
            if self.n_scale:
                # Scale-factor (and misalignment) columns of F: the interval means of C diag(f), C diag(w).
                w = np.zeros((b, 3)) if w_ib_b is None else np.asarray(w_ib_b, float)[:b]
                Cf = sums(tC * f_ib_b[:b, None, :], self._acc_Cf)
                Cw = sums(tC * w[:, None, :], self._acc_Cw)
                Cm = sums(tC[:, :, MISALIGNMENT[0]] * w[:, None, MISALIGNMENT[1]], self._acc_Cm)
                extra = (Cf, Cw, Cm)
            Ps = self._propagate(T, C_sum / T[:, None, None], f_sum / T[:, None], r_e[ends], C0, extra)
            out = list(zip(ends, Ps, strict=True))
            a = b
        if a < len(tau):
            self._accumulate(C_b_e[a:], r_e[a:], f_ib_b[a:], tau[a:], w_ib_b, a, acc)
        return out

    def _accumulate(
        self, C: NDArray, r: NDArray, f: NDArray, tau: list[float], w: NDArray | None, a: int, acc: float
    ) -> None:
        """Add samples to the interval means of ``F`` (``w``: rows from ``a``); ``acc``: the new time, s."""
        if self._acc_C0 is None:
            self._acc_C0 = C[0]
        self._acc_tau = acc
        tC = np.asarray(tau, float)[:, None, None] * C
        self._acc_C = self._acc_C + tC.sum(axis=0)
        self._acc_f_e = self._acc_f_e + (tC @ f[:, :, None]).sum(axis=0)[:, 0]
        self._acc_r_e = r[-1]
        if self.n_scale:
            self._acc_Cf = self._acc_Cf + (tC * f[:, None, :]).sum(axis=0)
            if w is not None:
                w = w[a : a + len(tau)]
                self._acc_Cw = self._acc_Cw + (tC * w[:, None, :]).sum(axis=0)
                if self.n_scale == 12:
                    self._acc_Cm = self._acc_Cm + (
                        tC[:, :, MISALIGNMENT[0]] * w[:, None, MISALIGNMENT[1]]
                    ).sum(axis=0)

    def flush(self) -> None:
        """Propagate the covariance over the time accumulated by :meth:`predict`."""
        tau = self._acc_tau
        if tau <= 0.0:
            return
        C0 = self._acc_C0
        extra = (self._acc_Cf[None], self._acc_Cw[None], self._acc_Cm[None]) if self.n_scale else None
        self._propagate(
            np.array([tau]),
            (self._acc_C / tau)[None],
            (self._acc_f_e / tau)[None],
            self._acc_r_e[None],
            [C0],
            extra,
        )

    def _propagate(
        self,
        tau: NDArray,
        C_mean: NDArray,
        f_e: NDArray,
        r_e: NDArray,
        C0: list[NDArray | None],
        scale_sums: tuple[NDArray, NDArray, NDArray] | None = None,
    ) -> list[NDArray]:
        """Propagate the covariance over ``K`` consecutive intervals (Groves eq. 14.72, 14.81, 3.14-3.15).

        ``F``, ``Phi`` and ``Q`` of every interval are made at once; ``x``, ``P`` and
        :attr:`Phi_since` are then carried through them.

        Parameters
        ----------
        tau : ndarray, shape (K,)
            Interval lengths, s.
        C_mean : ndarray, shape (K, 3, 3)
            Mean attitude over each interval.
        f_e : ndarray, shape (K, 3)
            Mean specific force over each interval, ECEF, m/s^2.
        r_e : ndarray, shape (K, 3)
            ECEF position at the end of each interval, m.
        C0 : list of ndarray
            Attitude at the start of each interval (motion history).
        scale_sums : tuple of ndarray, optional
            With the scale-factor states: the interval sums of ``tau C diag(f_b)``
            (K, 3, 3), ``tau C diag(w_b)`` (K, 3, 3) and, per misalignment element
            ``(i, j)``, ``tau C[:, i] w_j`` (K, 3, 6).

        Returns
        -------
        list of ndarray
            :attr:`P` after each interval (a new array each).
        """
        K, n = len(tau), self.n
        F = np.repeat(F_CONSTANT[None], K, axis=0)
        F[:, DV, DR] = gravity_gradient_ecef(r_e)
        fx, fy, fz = f_e[:, 0], f_e[:, 1], f_e[:, 2]
        F[:, 3, 7], F[:, 3, 8], F[:, 4, 8] = fz, -fy, fx  # F[DV, PSI] = -[f x]
        F[:, 4, 6], F[:, 5, 6], F[:, 5, 7] = -fz, fy, -fx
        F[:, DV, BA] = F[:, PSI, BG] = -C_mean
        self.F = F[-1]
        tau_l = tau.tolist()
        for k in range(K):
            # The previous interval's mean rate, from the attitudes at the starts of the two intervals.
            if self._prev_C0 is not None and C0[k] is not None and self._prev_tau > 0.0:
                self.motion.add(self._prev_tau, self._prev_f_e, self._prev_C0, C0[k])  # type: ignore[arg-type]
            self._prev_C0, self._prev_tau, self._prev_f_e = C0[k], tau_l[k], f_e[k]
        self._acc_tau = 0.0
        self._acc_C = np.zeros((3, 3))
        self._acc_f_e = np.zeros(3)
        self._acc_C0 = None
        self._acc_Cf = np.zeros((3, 3))
        self._acc_Cw = np.zeros((3, 3))
        self._acc_Cm = np.zeros((3, 6))
        t3 = tau[:, None, None]
        if self.n_scale or self.n_gm:
            Phi = self._transitions_extended(F, tau, C_mean, scale_sums)
        else:
            Ft = F * t3
            Phi = np.repeat(np.eye(n)[None], K, axis=0)
            Phi[:, :N_INS_STATES, :N_INS_STATES] = np.eye(N_INS_STATES) + Ft + 0.5 * (Ft @ Ft)
        Q = 0.5 * t3 * (Phi @ self._Q_c @ np.swapaxes(Phi, 1, 2) + self._Q_c)  # (process_noise)
        for sl, var, T in self._gm:
            # Exact discretisation of the Gauss-Markov bias states (Groves eq. 14.90).
            if math.isfinite(T) and T > 0.0:
                Q[:, sl, sl] = (1.0 - np.exp(-2.0 * t3 / T)) * var * _I3
        if self.gnss_process:
            # Exact discretisation of the Gauss-Markov states (Groves eq. 14.90).
            a = np.exp(-t3 / self.gnss_process.correlation_time)
            Phi[:, EPS, EPS] = a * _I3
            Q[:, EPS, EPS] = (1.0 - a * a) * self._gnss_var_e
        out = []
        x, P, since = self.x, self.P, self.Phi_since
        for k in range(K):
            x = Phi[k] @ x
            P = Phi[k] @ P @ Phi[k].T + Q[k]
            P = 0.5 * (P + P.T)
            since = Phi[k] @ since
            out.append(P)
        self.x, self.P, self.Phi_since = x, P, since
        return out

    def _transitions_extended(
        self,
        F15: NDArray,
        tau: NDArray,
        C_mean: NDArray,
        scale_sums: tuple[NDArray, NDArray, NDArray] | None,
    ) -> NDArray:
        """``Phi`` (Groves eq. 14.72) of ``K`` intervals, with the scale-factor and bias-state columns of F.

        The scale-factor errors enter as :func:`~insgps_ros.nav.error_model.scale_factor_coupling`
        (the interval means of ``C diag(f)`` and ``C diag(w)``), the misalignments as
        ``psi_dot = -C dM_g w`` (element ``(i, j)``: ``-C[:, i] w_j``), the Gauss-Markov
        bias states as the biases do (``-C_b_e``, Groves eq. 14.48), decaying with
        ``exp(-tau / T)`` (eq. 14.90, exact). The GNSS states' block is set by the caller.

        Returns
        -------
        ndarray, shape (K, n, n)
        """
        K, n = len(tau), self.n
        ins = np.r_[0:N_INS_STATES, self.SA.start : n]  # INS, scale and bias states
        m = len(ins)
        o = N_INS_STATES - self.SA.start  # offset of the states after the INS ones in ``ins``

        def at(sl: slice) -> slice:
            return slice(sl.start + o, sl.stop + o)

        F = np.zeros((K, m, m))
        F[:, :N_INS_STATES, :N_INS_STATES] = F15
        t3 = tau[:, None, None]
        if self.n_scale and scale_sums is not None:
            Cf, Cw, Cm = scale_sums
            F_v_sa, F_psi_sg = scale_factor_coupling(Cf / t3, Cw / t3)
            F[:, DV, at(self.SA)] = F_v_sa
            F[:, PSI, at(self.SG)] = F_psi_sg
            if self.n_scale == 12:
                F[:, PSI, at(self.MG)] = -Cm / t3
        if self.n_gm:
            F[:, DV, at(self.GA)] = -C_mean
            F[:, PSI, at(self.GG)] = -C_mean
            for sl, _, T in self._gm:
                if math.isfinite(T) and T > 0.0:
                    F[:, at(sl), at(sl)] = -_I3 / T
        Ft = F * t3
        Phi = np.repeat(np.eye(n)[None], K, axis=0)
        Phi[:, ins[:, None], ins[None, :]] = np.eye(m) + Ft + 0.5 * (Ft @ Ft)  # (transition_matrix)
        for sl, _, T in self._gm:
            if math.isfinite(T) and T > 0.0:
                Phi[:, sl, sl] = np.exp(-tau / T)[:, None, None] * _I3  # exact (Groves eq. 14.90)
        return Phi

    def add_imu_gap(self, gap: float, noise: NDArray | None = None) -> None:
        """Grow the covariance for an IMU gap of ``gap`` s just propagated over.

        The bridge error comes from the motion seen before the gap
        (:meth:`insgps_ros.nav.imu_gaps.MotionHistory.bridge_covariance`); ``noise``
        (6x6, the white noise of the one bridging sample, specific force and rate)
        adds :func:`insgps_ros.nav.imu_gaps.gap_covariance`. Call after the
        :meth:`predict` that spans the gap.
        """
        self.flush()
        Q = self.motion.bridge_covariance(gap, self.F)
        if Q is not None:
            self.P[:N_INS_STATES, :N_INS_STATES] += Q
        if noise is not None:
            self.P[:N_INS_STATES, :N_INS_STATES] += gap_covariance(self.F, noise, gap)
        # The gap's bridged interval is no sample of the motion.
        self._prev_C0 = None

    def update(
        self, z: NDArray, H: NDArray, R: NDArray, gate_probability: float | None = None
    ) -> UpdateResult:
        """Measurement update with the Joseph form (paper eq. 16-19; Groves eq. 3.21-3.25).

        Parameters
        ----------
        z : ndarray, shape (m,)
            Measurement of the error state.
        H : ndarray, shape (m, 18) or (m, n)
            Measurement matrix; columns beyond ``n`` are ignored.
        R : ndarray, shape (m, m)
            Measurement noise covariance.
        gate_probability : float, optional
            Chi-square acceptance probability of the innovation gate; None disables it.

        Returns
        -------
        UpdateResult
        """
        self.flush()
        H = self._columns(H)
        y = z - H @ self.x
        PHt = self.P @ H.T
        S = H @ PHt + R
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                nis = float(y @ np.linalg.solve(S, y))
        except np.linalg.LinAlgError:  # a singular S: no update
            nis = math.nan
        # NaN-safe: a NaN (or inf) NIS is a rejection, and so is every NIS without a gate if not finite.
        threshold = math.inf if gate_probability is None else chi2_threshold(gate_probability, len(z))
        if not nis <= threshold or not math.isfinite(nis):
            return UpdateResult(y, S, nis, False)
        K = np.linalg.solve(S, PHt.T).T
        self.x = self.x + K @ y
        IKH = np.eye(self.n) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.Phi_since = np.eye(self.n)
        return UpdateResult(y, S, nis, True)

    def correct(self, nav: NavState, b_a: NDArray, b_g: NDArray) -> tuple[NavState, NDArray, NDArray]:
        """Feed the INS-error estimate back and reset it (closed loop; Groves eq. 14.7-14.10).

        Parameters
        ----------
        nav : NavState
            INS solution to correct.
        b_a, b_g : ndarray, shape (3,)
            Current accelerometer (m/s^2) and gyro (rad/s) bias estimates.

        Returns
        -------
        nav, b_a, b_g
            Corrected solution and bias estimates.
        """
        x = self.x
        corrected = correct_nav(nav, x[:N_INS_STATES])
        b_a, b_g = b_a - x[BA], b_g - x[BG]
        if self.n_gm:  # the bias error is the sum of the two parts
            b_a, b_g = b_a - x[self.GA], b_g - x[self.GG]
            self.x[self.GA.start : self.n] = 0.0
        self.x[:N_INS_STATES] = 0.0
        return corrected, b_a, b_g

    def correct_scale(self, s_a: NDArray, s_g: NDArray) -> tuple[NDArray, NDArray]:
        """Feed the scale-factor estimate back and reset it (closed loop, as :meth:`correct` the biases).

        Parameters
        ----------
        s_a, s_g : ndarray, shape (3,)
            Current accelerometer and gyro scale-factor estimates, fractions.

        Returns
        -------
        s_a, s_g : ndarray, shape (3,)
            Corrected estimates (unchanged without scale-factor states).
        """
        if not self.n_scale:
            return s_a, s_g
        s_a, s_g = s_a - self.x[self.SA], s_g - self.x[self.SG]
        self.x[self.SA] = 0.0
        self.x[self.SG] = 0.0
        return s_a, s_g

    def correct_misalignment(self, m_g: NDArray) -> NDArray:
        """Feed the gyro misalignment estimate back and reset it.

        Six elements, at :data:`~insgps_ros.nav.error_model.MISALIGNMENT` of the gyro matrix, rad.
        """
        if self.n_scale != 12:
            return m_g
        m_g = m_g - self.x[self.MG]
        self.x[self.MG] = 0.0
        return m_g

    def _columns(self, H: NDArray) -> NDArray:
        """``H`` laid out for this filter's states.

        ``H`` with ``n`` columns is taken as it is; otherwise its columns are the
        15 INS states and, if present, the 3 GNSS states (the layout of
        :mod:`insgps_ros.nav.measurements`): those the filter has are kept, the
        scale-factor columns are zero.
        """
        if H.shape[1] == self.n:
            return H
        out = np.zeros((H.shape[0], self.n))
        out[:, :N_INS_STATES] = H[:, :N_INS_STATES]
        if self.gnss_process is not None and H.shape[1] >= N_INS_STATES + 3:
            out[:, EPS] = H[:, EPS]
        return out

    @property
    def feedback_mask(self) -> NDArray:
        """True for the states fed back and reset at each update (INS, scale factors)."""
        m = np.zeros(self.n, bool)
        m[:N_INS_STATES] = True
        m[self.SA.start : self.n] = True
        return m
