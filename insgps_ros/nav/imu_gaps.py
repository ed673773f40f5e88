"""The covariance of bridging an IMU gap: what the missing samples add to the INS errors (Groves eq. 14.48).

Over a gap in the IMU samples the INS integrates the one sample after the gap
in place of the missing ones. The error of that bridge reaches the INS errors
through the system model (Groves eq. 14.48 over the gap, ``F`` constant):

* :func:`gap_input_matrix` and :func:`gap_covariance`: a constant input error
  (the white noise of the bridging sample), through the discrete input matrix
  ``Gamma`` (Groves eq. 3.36 with the series of ``Phi``, eq. 14.72);
* :class:`MotionHistory`: the error that the motion before the gap gives (the
  input changing while the bridge holds it constant), its covariance taken
  empirically from the recent specific force and rate.

:meth:`insgps_ros.nav.ekf.ErrorStateEKF.add_imu_gap` adds both to ``P``. The
errors are the INS states of :mod:`insgps_ros.nav.error_model`.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.error_model import DR, DV, N_INS_STATES, PSI
from insgps_ros.nav.rotation import dcm_to_rotvec

_I3 = np.eye(3)


def gap_input_matrix(F: NDArray, gap: float) -> NDArray:
    """``Gamma``: how a constant error of the IMU input over a gap reaches the INS errors.

    Over an IMU gap of ``gap`` seconds the INS integrates one sample (the one
    after the gap) in place of the missing ones. The error of that bridge,
    ``u = [df_e, dw_e]`` (specific force m/s^2 and angular rate rad/s, ECEF),
    enters like the bias states do (Groves eq. 14.48: ``dv_dot = ... + df``,
    ``psi_dot = ... + dw``), ``dx_dot = F dx + G u`` with ``G`` the 15x6 matrix
    of identity blocks at ``dv`` and ``psi``. Held constant over the gap it gives
    ``dx(gap) = Gamma u`` with the discrete input matrix (Groves eq. 3.36 with
    the series of ``Phi``, eq. 14.72)::

        Gamma = integral_0^gap Phi(s) ds G = (gap I + F gap^2 / 2 + F^2 gap^3 / 6) G

    so ``dpsi = dw gap``, ``dv = df gap - [f x] dw gap^2 / 2`` and
    ``dr = df gap^2 / 2 - [f x] dw gap^3 / 6`` to the orders that matter.

    Parameters
    ----------
    F : ndarray, shape (15, 15)
        System matrix at the gap (:func:`insgps_ros.nav.error_model.system_matrix_e`).
    gap : float
        Length of the gap, s.

    Returns
    -------
    Gamma : ndarray, shape (15, 6)
    """
    G = np.zeros((N_INS_STATES, 6))
    G[DV, 0:3] = _I3
    G[PSI, 3:6] = _I3
    Ft = F * gap
    return gap * (G + (Ft @ G) / 2.0 + (Ft @ (Ft @ G)) / 6.0)


class MotionHistory:
    """Recent specific force and angular rate (ECEF), to size the error of bridging an IMU gap.

    Fed at the covariance-propagation rate with interval means (the rate as the
    attitudes at the interval's start and end: it is made from them only when a
    gap asks, not at every propagation). Over a gap of
    ``gap`` seconds the INS integrates the one sample after the gap in place of
    the missing ones, so its input is wrong by ``e(s) = x_end - x(s)`` (``x``:
    the specific force ``f`` or the rate ``w``, ``s`` from the start of the gap).
    The INS errors at the end of the gap are integrals of that error (Groves
    eq. 14.48 over the gap, ``F`` constant)::

        A_x = int_0^gap e_x ds,  B_x = int_0^gap int_0^s e_x,  C_w = int_0^gap int_0^s int_0^u e_w
        dpsi = A_w,   dv = A_f + F_vpsi B_w,   dr = B_f + F_vpsi C_w      (F_vpsi = -[f_e x])

    :meth:`bridge_covariance` takes the covariance of each of ``A_f, B_f, A_w, B_w,
    C_w`` empirically from the motion seen before the gap (every window of the
    history that long, its last value standing for the bridging sample; the
    correlations between them are left out, see there) and maps it to the 15
    INS states. Waves (an oscillating rate) give a large attitude error
    with a velocity error of its own, a steady turn almost none; a constant input
    error would tie velocity to attitude (``dv = F_vpsi dpsi gap / 2``), which an
    oscillating error does not do.

    Parameters
    ----------
    span : float
        History kept, s.
    """

    def __init__(self, span: float = 30.0) -> None:
        self.span = span
        self._t: deque[float] = deque()  # end of each interval, s (from 0 at the first)
        self._tau: deque[float] = deque()
        self._x: deque[tuple[NDArray, NDArray, NDArray]] = deque()  # f_e, C_b_e at the start and end
        self._clock = 0.0

    def add(self, tau: float, f_e: NDArray, C_start: NDArray, C_end: NDArray) -> None:
        """One interval of ``tau`` s: mean specific force ``f_e`` (ECEF, m/s^2), attitude (body to ECEF)
        at its start and at its end (the arrays are kept, not copied: not to be changed after)."""
        self._clock += tau
        self._t.append(self._clock)
        self._tau.append(tau)
        self._x.append((f_e, C_start, C_end))
        while self._t and self._t[0] < self._clock - self.span:
            self._t.popleft()
            self._tau.popleft()
            self._x.popleft()

    def clear(self) -> None:
        """Forget the motion (the filter restarted)."""
        self._t.clear()
        self._tau.clear()
        self._x.clear()

    def bridge_covariance(self, gap: float, F: NDArray) -> NDArray | None:
        """Covariance (15x15) the bridge of a ``gap`` s gap adds to the INS errors, or None.

        Windows as long as the gap are taken from the history (at most as long
        as the history; a longer gap scales the integrals by powers of the
        ratio). None with less than a second of history.

        Parameters
        ----------
        gap : float
            Length of the gap, s.
        F : ndarray, shape (15, 15)
            System matrix at the gap (its ``dv/psi`` block is used).
        """
        n = len(self._t)
        if n < 3 or self._t[-1] - self._t[0] < 1.0:
            return None
        tau = np.array(self._tau)
        # [f_e, w_e] per interval, the mean rate from the attitudes (ECEF, rad/s).
        x = np.array(
            [
                np.concatenate([f, dcm_to_rotvec(C1 @ C0.T) / t])
                for (f, C0, C1), t in zip(self._x, self._tau, strict=True)
            ]
        )
        span = float(tau.sum())
        lag = min(gap, 0.5 * span)
        m = max(1, round(lag / float(np.median(tau))))
        if m >= n:
            return None
        samples = []
        for j in range(m, n):  # window j-m+1 .. j, bridged with x[j]
            tw = tau[j - m + 1 : j + 1, None]
            e = x[j] - x[j - m + 1 : j + 1]
            A = np.cumsum(tw * e, axis=0)  # angle / velocity error along the window
            B = np.cumsum(tw * (A - 0.5 * tw * e), axis=0)  # trapezoid of A
            C = np.sum(tw * (B - 0.5 * tw * (A - 0.5 * tw * e)), axis=0)
            samples.append(np.concatenate([A[-1, :3], B[-1, :3], A[-1, 3:], B[-1, 3:], C[3:]]))
        S = np.array(samples)
        # Scale a window shorter than the gap: the k-th integral grows with (gap / lag)^k.
        r = gap / (m * float(np.median(tau)))
        S = S * np.repeat([r, r * r, r, r * r, r**3], 3)
        cov = (S.T @ S) / len(S)
        # Keep only the covariance within each integral: the history's few independent windows give
        # noisy cross-correlations, which would let the first fix after the gap turn a velocity
        # error into a tilt of the wrong axis. Without them the tilt comes from the velocity growth.
        mask = np.kron(np.eye(5), np.ones((3, 3)))
        cov = cov * mask
        F_vpsi = F[DV, PSI]
        M = np.zeros((N_INS_STATES, 15))
        M[DR, 3:6] = _I3
        M[DR, 12:15] = F_vpsi
        M[DV, 0:3] = _I3
        M[DV, 9:12] = F_vpsi
        M[PSI, 6:9] = _I3
        return M @ cov @ M.T


def gap_covariance(F: NDArray, Sigma_u: NDArray, gap: float) -> NDArray:
    """Covariance an IMU gap adds to the 15 INS error states: ``Gamma Sigma_u Gamma^T``.

    Parameters
    ----------
    F : ndarray, shape (15, 15)
        System matrix at the gap.
    Sigma_u : ndarray, shape (6, 6)
        Covariance of a constant bridge error ``[df_e, dw_e]`` (the white noise of the bridging sample).
    gap : float
        Length of the gap, s.
    """
    Gamma = gap_input_matrix(F, gap)
    return Gamma @ Sigma_u @ Gamma.T
