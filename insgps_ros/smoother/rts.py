"""The Rauch-Tung-Striebel backward pass over the forward filter's epochs.

:func:`rts_backward` runs the fixed-interval smoother backwards over the
epochs of :class:`~insgps_ros.smoother.store.EpochStore` (Rauch, Tung &
Striebel, AIAA J. 3(8), 1965; Brown & Hwang, 4th ed., section 6.2), with the
closed-loop filter's feedback carried as a known shift: per epoch the smoothed
error ``s~_k`` of the corrected nominal and its covariance ``P^s_k``. The
formulation is in :mod:`insgps_ros.smoother`. :func:`gain`,
:func:`smoothed_cov` and :func:`x_tilde` are its steps, also used between
epochs by :mod:`insgps_ros.smoother.imu_pass`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.error_model import N_INS_STATES
from insgps_ros.smoother.layout import Tri, gm_states, scale_states, smoothed_dtype

__all__ = ["Q_CONSISTENCY", "gain", "rts_backward", "smoothed_cov", "x_tilde"]


def gain(P_pred: NDArray, Phi: NDArray, P: NDArray) -> NDArray:
    """The smoother gain ``C = P Phi^T P_pred^-1`` by a solve, ``P_pred`` scaled to unit diagonal first.

    ``C_k = P_k^+ Phi_{k+1}^T (P_{k+1}^-)^-1`` at an epoch, ``C(t) = Pp B^T
    (P_{k+1}^-)^-1`` between two (:mod:`insgps_ros.smoother`; Brown & Hwang,
    section 6.2).

    Parameters
    ----------
    P_pred : ndarray, shape (n, n)
        The forward prediction at the next epoch, ``P_{k+1}^-`` (positive
        diagonal), in the error-state units of :mod:`insgps_ros.nav.error_model`.
    Phi : ndarray, shape (n, n)
        Transition to the next epoch: ``Phi_{k+1}``, or ``B = Phi(t_{k+1}, t)``.
    P : ndarray, shape (n, n)
        The covariance at the earlier time (symmetric): ``P_k^+``, or ``Pp``.

    Returns
    -------
    ndarray, shape (n, n)
        The gain ``C``.
    """
    d = np.sqrt(np.diag(P_pred))
    R = P_pred / np.outer(d, d)
    Ct = np.linalg.solve(R, (Phi @ P) / d[:, None]) / d[:, None]
    return Ct.T


def smoothed_cov(P: NDArray, Phi: NDArray, C: NDArray, P_pred: NDArray, P_s_next: NDArray) -> NDArray:
    """``P^s = P + C (P^s_next - P_pred) C^T`` as ``(I - C Phi) P (I - C Phi)^T + C (Q + P^s_next) C^T``.

    With ``Q = P_pred - Phi P Phi^T`` (symmetrised), a sum of positive
    semi-definite terms (:mod:`insgps_ros.smoother`, "Backward pass").

    Parameters
    ----------
    P : ndarray, shape (n, n)
        The forward covariance at the earlier time, ``P_k^+`` (or ``Pp``), in the
        error-state units of :mod:`insgps_ros.nav.error_model`.
    Phi : ndarray, shape (n, n)
        Transition to the next epoch, ``Phi_{k+1}`` (or ``B``).
    C : ndarray, shape (n, n)
        The smoother gain (:func:`gain`).
    P_pred : ndarray, shape (n, n)
        The forward prediction at the next epoch, ``P_{k+1}^-``.
    P_s_next : ndarray, shape (n, n)
        The smoothed covariance at the next epoch, ``P^s_{k+1}``.

    Returns
    -------
    ndarray, shape (n, n)
        ``P^s_k`` (or ``P^s(t)``), symmetric.
    """
    Q = P_pred - Phi @ P @ Phi.T
    IC = np.eye(len(P)) - C @ Phi
    P_s = IC @ P @ IC.T + C @ (0.5 * (Q + Q.T) + P_s_next) @ C.T
    return 0.5 * (P_s + P_s.T)


def x_tilde(x_plus: NDArray, n_gm: int = 0) -> NDArray:
    """The error estimate of the corrected nominal, ``x~_k = x_k^+ - u_k``: ``x^+``, fed-back part zeroed.

    The feedback ``u_k`` holds the INS states (the first
    :data:`~insgps_ros.nav.error_model.N_INS_STATES`), the scale-factor (and gyro
    misalignment) states and the Gauss-Markov bias states (the last ones, if
    any); the GNSS error states are kept (:mod:`insgps_ros.smoother`).

    Parameters
    ----------
    x_plus : ndarray, shape (n,)
        The forward filter's estimate after the update, ``x_k^+``.
    n_gm : int, optional
        Gauss-Markov bias states at the end of the state (0 or 6,
        :func:`~insgps_ros.smoother.layout.gm_states`).

    Returns
    -------
    ndarray, shape (n,)
        ``x~_k``, a new array.
    """
    x = np.array(x_plus, dtype=float)
    x[:N_INS_STATES] = 0.0
    k = scale_states(len(x) - n_gm) + n_gm  # (the Gauss-Markov bias states, last, are fed back too)
    if k:
        x[-k:] = 0.0
    return x


#: Smallest eigenvalue of ``Q_k`` scaled by the prediction's sigmas below which two epochs are not
#: taken to follow from each other (on the test runs it is 3e-9 to 3e-8; an update or reset the
#: forward filter did not record makes it strongly negative).
Q_CONSISTENCY = -1e-6


def _follows(Q: NDArray, P_pred: NDArray) -> bool:
    """True if ``Q = P_{k+1}^- - Phi P_k^+ Phi^T`` is a process noise (positive semi-definite)."""
    d = np.sqrt(np.diag(P_pred))
    return bool(np.linalg.eigvalsh(Q / np.outer(d, d))[0] >= Q_CONSISTENCY)


def rts_backward(records: NDArray, out: NDArray | None = None) -> NDArray:
    """The backward (RTS) pass over the forward epochs (:mod:`insgps_ros.smoother`, "Backward pass").

    Parameters
    ----------
    records : ndarray of :func:`~insgps_ros.smoother.layout.record_dtype`
        The forward epochs in time order
        (:meth:`~insgps_ros.smoother.store.EpochStore.records`).
    out : ndarray of :func:`~insgps_ros.smoother.layout.smoothed_dtype`, optional
        Where to write (:meth:`~insgps_ros.smoother.store.EpochStore.allocate_smoothed`);
        allocated if None.

    Returns
    -------
    ndarray of :func:`~insgps_ros.smoother.layout.smoothed_dtype`
        Per epoch ``s`` = ``s~_k`` (smoothed error of the corrected nominal),
        ``d_next`` = ``s_{k+1} - x_{k+1}^-``, ``P`` = ``P^s_k`` (upper triangle) and
        ``linked``. Two epochs are not linked across a change of segment, or
        when ``P_{k+1}^-`` is not ``Phi P_k^+ Phi^T`` plus a process noise
        (something changed the filter between them without a record): each
        part is then smoothed on its own rather than wrongly.
    """
    N = len(records)
    n = records.dtype["x_plus"].shape[0]
    n_gm = gm_states(records.dtype)
    if out is None:
        out = np.zeros(N, smoothed_dtype(n))
    if N == 0:
        return out
    tri = Tri(n)
    s_t = np.zeros(n)
    P_s = np.zeros((n, n))
    for k in range(N - 1, -1, -1):
        cur = records[k]
        x_t = x_tilde(cur["x_plus"], n_gm)
        P_plus = tri.unpack(cur["P_plus"])
        linked = k < N - 1 and records[k + 1]["segment"] == cur["segment"]
        if linked:
            nxt = records[k + 1]
            Phi = np.array(nxt["Phi"])
            P_minus = tri.unpack(nxt["P_minus"])
            linked = _follows(P_minus - Phi @ P_plus @ Phi.T, P_minus)
        if not linked:
            d_next = np.zeros(n)
            s_t, P_s = x_t, P_plus
        else:
            s_next = s_t.copy()
            s_next[:N_INS_STATES] += nxt["x_plus"][:N_INS_STATES]  # back to the pre-feedback nominal
            d_next = s_next - nxt["x_minus"]  # s_{k+1} - x_{k+1}^-
            C = gain(P_minus, Phi, P_plus)  # C_k = P_k^+ Phi_{k+1}^T (P_{k+1}^-)^-1
            s_t = x_t + C @ d_next  # s~_k = x~_k + C_k (s_{k+1} - x_{k+1}^-)
            P_s = smoothed_cov(P_plus, Phi, C, P_minus, P_s)  # P^s_k
        row = out[k]
        row["t"], row["s"], row["d_next"], row["P"] = cur["t"], s_t, d_next, tri.pack(P_s)
        row["linked"] = linked
    return out
