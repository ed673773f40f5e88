"""Strapdown inertial navigation in ECEF (Groves section 5.2 and 5.5; paper eq. 1-5).

The IMU delivers, at each sample time ``t_k``, the mean specific force
``f_ib_b`` (m/s^2) and the mean angular rate ``w_ib_b`` (rad/s) over the
interval ``(t_{k-1}, t_k]``, i.e. the velocity and attitude increments divided
by the interval ``tau``. The body frame b is the IMU frame (FLU, REP-145).

One mechanisation step (Groves eq. 5.73, 5.84-5.86, 5.36, 5.38):

* attitude: ``C_b_e(+) = Rz(w_ie tau)^T C_b_e(-) exp([alpha_ib_b x])``; the
  exact Earth rotation over the interval replaces the first-order
  ``I - Omega_ie tau`` of eq. 5.73,
* specific-force frame transformation with the averaged attitude ``C_bar``
  (eq. 5.84-5.86),
* velocity: ``v(+) = v(-) + (C_bar f_ib_b + g(r(-)) - 2 Omega_ie v(-)) tau``,
  with gravity ``g`` = J2 gravitation + centrifugal (eq. 2.133, 2.142),
* position: trapezoidal ``r(+) = r(-) + (v(-) + v(+)) tau / 2``.

:func:`inverse_mechanise` is the exact inverse: given a trajectory sampled at
the IMU times it returns the IMU output that this mechanisation integrates
back onto that trajectory. The simulator uses it to make the ideal IMU.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from itertools import chain
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.earth import _J2_TERM, MU, OMEGA_IE, OMEGA_IE_SKEW, gravity_ecef
from insgps_ros.nav.rotation import dcm_to_rotvec, skew

#: :func:`integrate` steps fewer samples than this in floats, more with numpy (the faster side of each).
BLOCK_INTEGRATE = 80
#: Longest piece :func:`_advance_block` takes at once (its scan is log2 of it deep).
BLOCK_MAX = 1024
#: Passes of :func:`_velocities_positions` at most; the bound on the next pass's change that ends them, m.
_PASSES, _CONVERGED = 8, 1e-9
_F = TypeVar("_F", float, NDArray)
_I3 = np.eye(3)


@dataclass
class NavState:
    """Navigation solution of the IMU origin.

    Attributes
    ----------
    t : float
        Time, s.
    r_e : ndarray, shape (3,)
        ECEF position, m.
    v_e : ndarray, shape (3,)
        ECEF velocity relative to the Earth, resolved in ECEF, m/s.
    C_b_e : ndarray, shape (3, 3)
        Attitude, body (IMU, FLU) to ECEF.
    """

    t: float
    r_e: NDArray
    v_e: NDArray
    C_b_e: NDArray

    def copy(self) -> NavState:
        """Deep copy."""
        return replace(self, r_e=self.r_e.copy(), v_e=self.v_e.copy(), C_b_e=self.C_b_e.copy())


def earth_rotation(tau: float | NDArray) -> NDArray:
    """``Rz(w_ie tau)^T``: ECEF frame rotation over ``tau`` seconds, shape (..., 3, 3)."""
    a = OMEGA_IE * np.asarray(tau, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*np.shape(a), 3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = s
    R[..., 1, 0] = -s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


def _rodrigues_scalar(a2: float) -> tuple[float, float, float]:
    """:func:`_rodrigues_coefficients` of one float (the per-sample hot loop)."""
    if a2 < 1e-8:
        return 1.0 - a2 / 6.0, 0.5 - a2 / 24.0, 1.0 / 6.0 - a2 / 120.0
    a = math.sqrt(a2)
    s1 = math.sin(a) / a
    return s1, 2.0 * math.sin(0.5 * a) ** 2 / a2, (1.0 - s1) / a2


def _rodrigues_coefficients(a2: NDArray | float) -> tuple:
    """``sin(a)/a``, ``(1-cos a)/a^2`` and ``(1 - sin(a)/a)/a^2`` of ``a^2``, series near zero.

    ``(1-cos a)/a^2`` is evaluated as ``2 sin^2(a/2)/a^2``, free of cancellation.
    """
    if np.ndim(a2) == 0:
        return _rodrigues_scalar(float(a2))
    a2 = np.asarray(a2, dtype=float)
    small = a2 < 1e-8
    any_small = bool(small.any())
    safe_a2 = np.where(small, 1.0, a2) if any_small else a2
    a = np.sqrt(safe_a2)
    s1 = np.sin(a) / a
    s2 = 2.0 * np.sin(0.5 * a) ** 2 / safe_a2
    s3 = (1.0 - s1) / safe_a2
    if any_small:
        x = a2[small]
        s1[small], s2[small], s3[small] = 1.0 - x / 6.0, 0.5 - x / 24.0, 1.0 / 6.0 - x / 120.0
    return s1, s2, s3


def body_rotation(alpha_ib_b: ArrayLike) -> tuple[NDArray, NDArray]:
    """Body-frame attitude increment and averaging matrix (Groves eq. 5.73 and 5.86).

    Parameters
    ----------
    alpha_ib_b : array_like, shape (..., 3)
        Attitude increment ``w_ib_b tau``, rad.

    Returns
    -------
    C_new_old : ndarray, shape (..., 3, 3)
        ``exp([alpha x])``: rotation from the body frame at the end of the
        interval to the body frame at its start.
    C_avg : ndarray, shape (..., 3, 3)
        ``C_b_bbar``: averages the specific force over the interval (eq. 5.86).
    """
    alpha = np.asarray(alpha_ib_b, dtype=float)
    A = skew(alpha)
    A2 = A @ A
    if alpha.ndim == 1:
        s1, s2, s3 = _rodrigues_coefficients(float(alpha @ alpha))
        return _I3 + s1 * A + s2 * A2, _I3 + s2 * A + s3 * A2
    s1, s2, s3 = (c[..., None, None] for c in _rodrigues_coefficients(np.sum(alpha * alpha, axis=-1)))
    return _I3 + s1 * A + s2 * A2, _I3 + s2 * A + s3 * A2


def _floats3(a: ArrayLike) -> list[float]:
    """A 3-vector as three Python floats (cheap for a 1-D float array)."""
    if type(a) is np.ndarray and a.ndim == 1:
        return a.tolist()
    return np.asarray(a, dtype=float).reshape(3).tolist()


def _terms(tau: _F, f: tuple[_F, _F, _F], w: tuple[_F, _F, _F], rodrigues: Callable) -> tuple[_F, ...]:
    """The terms of a step that depend on the sample alone, of floats or elementwise of arrays.

    The same expressions for one sample in floats (:func:`_increment`) and for
    a block with numpy (:func:`_increments`): IEEE arithmetic, so the same
    floats. ``rodrigues`` gives ``sin(a)/a``, ``(1-cos a)/a^2`` and
    ``(1 - sin(a)/a)/a^2`` of ``a^2``.

    Returns ``(tau, fx, fy, fz, gx, gy, gz, E00, ..., E22)``: the interval (s),
    the specific force ``f_ib_b`` (m/s^2), the averaged specific force
    ``C_b_bbar f_ib_b`` (Groves eq. 5.86) and the attitude increment
    ``E = exp([alpha x]) = I + s1 A + s2 A^2``, ``A = [alpha x]``,
    ``alpha = w_ib_b tau`` (eq. 5.73), row-major.
    """
    fx, fy, fz = f
    ax, ay, az = w[0] * tau, w[1] * tau, w[2] * tau
    a2 = ax * ax + ay * ay + az * az
    s1, s2, s3 = rodrigues(a2)
    # C_avg f = f + s2 (alpha x f) + s3 (alpha (alpha . f) - a2 f), since [a x]^2 = a a^T - a2 I.
    af = ax * fx + ay * fy + az * fz
    gx = fx + s2 * (ay * fz - az * fy) + s3 * (ax * af - a2 * fx)
    gy = fy + s2 * (az * fx - ax * fz) + s3 * (ay * af - a2 * fy)
    gz = fz + s2 * (ax * fy - ay * fx) + s3 * (az * af - a2 * fz)
    return (
        tau, fx, fy, fz, gx, gy, gz,
        1.0 + s2 * (ax * ax - a2), s2 * (ax * ay) - s1 * az, s2 * (ax * az) + s1 * ay,
        s2 * (ay * ax) + s1 * az, 1.0 + s2 * (ay * ay - a2), s2 * (ay * az) - s1 * ax,
        s2 * (az * ax) - s1 * ay, s2 * (az * ay) + s1 * ax, 1.0 + s2 * (az * az - a2),
    )  # fmt: skip


def _increment(tau: float, f: list[float], w: list[float]) -> tuple[float, ...]:
    """What :func:`_advance` takes for one sample: :func:`_terms` and ``cos``, ``sin`` of ``w_ie tau``."""
    e = OMEGA_IE * tau
    return (*_terms(tau, (f[0], f[1], f[2]), (w[0], w[1], w[2]), _rodrigues_scalar), math.cos(e), math.sin(e))


def _rodrigues_math(a2: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`_rodrigues_scalar` elementwise: numpy arithmetic, the sines by :mod:`math` (the same floats)."""
    small = a2 < 1e-8
    safe_a2 = np.where(small, 1.0, a2)
    a = np.sqrt(safe_a2)
    s1 = np.array([math.sin(x) for x in a.tolist()]) / a
    sin_half = np.array([math.sin(x) for x in (0.5 * a).tolist()])
    return (
        np.where(small, 1.0 - a2 / 6.0, s1),
        np.where(small, 0.5 - a2 / 24.0, 2.0 * sin_half**2 / safe_a2),
        np.where(small, 1.0 / 6.0 - a2 / 120.0, (1.0 - s1) / safe_a2),
    )


def _increments(tau: NDArray, f: NDArray, w: NDArray) -> list[list[float]]:
    """:func:`_increment` of ``N`` samples, the same floats.

    Parameters
    ----------
    tau : ndarray, shape (N,)
        Intervals, s.
    f, w : ndarray, shape (N, 3)
        Bias-corrected specific force (m/s^2) and angular rate (rad/s), body frame.
    """
    cols = _terms(tau, (f[:, 0], f[:, 1], f[:, 2]), (w[:, 0], w[:, 1], w[:, 2]), _rodrigues_math)
    e = (OMEGA_IE * tau).tolist()
    rows = np.empty((len(cols) + 2, len(tau)))
    rows[: len(cols)] = cols
    rows[-2] = [math.cos(x) for x in e]
    rows[-1] = [math.sin(x) for x in e]
    return rows.T.tolist()  # (one list per sample: cheaper than zipping the columns)


def _advance(increments: Sequence[Sequence[float]], x: tuple[float, ...]) -> list[tuple[float, ...]]:
    """The mechanisation steps (the per-sample hot loop) from state ``x``, in plain floats.

    Parameters
    ----------
    increments : sequence of sequences of float
        Per sample, what :func:`_increment` gives.
    x : tuple of 15 floats
        ``(r_e, v_e, C_b_e row-major)`` before the first sample (m, m/s).

    Returns
    -------
    list of tuple
        ``x`` after each sample.

    The recursion of the step in scalar arithmetic (the 3x3 products written
    out, gravity, :func:`~insgps_ros.nav.earth.gravity_ecef_xyz`, inline): about
    3 us per step against 25 us with numpy products; the results agree with
    those to rounding.
    """  # fmt: skip
    rx, ry, rz, vx, vy, vz, c00, c01, c02, c10, c11, c12, c20, c21, c22 = x
    mu, j2, w2, two_w, half_w = MU, _J2_TERM, OMEGA_IE * OMEGA_IE, 2.0 * OMEGA_IE, 0.5 * OMEGA_IE
    out: list[tuple[float, ...]] = []
    for tau, fx, fy, fz, gx, gy, gz, e00, e01, e02, e10, e11, e12, e20, e21, e22, ce, se in increments:
        # Groves eq. 5.84-5.85: f_ib_e = C_old C_avg f - tau/2 Omega_ie C_old f.
        half_w_tau = half_w * tau
        ox = c00 * fx + c01 * fy + c02 * fz
        oy = c10 * fx + c11 * fy + c12 * fz
        fex = c00 * gx + c01 * gy + c02 * gz + half_w_tau * oy
        fey = c10 * gx + c11 * gy + c12 * gz - half_w_tau * ox
        fez = c20 * gx + c21 * gy + c22 * gz
        # Gravity: J2 gravitation plus centrifugal (Groves eq. 2.142, 2.133).
        r2 = rx * rx + ry * ry + rz * rz
        k = j2 / r2
        zr2 = rz * rz / r2
        c = -mu / (r2 * math.sqrt(r2))
        s_xy = c * (1.0 + k * (1.0 - 5.0 * zr2))
        gvx, gvy, gvz = s_xy * rx + w2 * rx, s_xy * ry + w2 * ry, c * (1.0 + k * (3.0 - 5.0 * zr2)) * rz
        # Groves eq. 5.36: velocity with gravity and Coriolis (centrifugal is inside g).
        nvx = vx + (fex + gvx + two_w * vy) * tau
        nvy = vy + (fey + gvy - two_w * vx) * tau
        nvz = vz + (fez + gvz) * tau
        # Groves eq. 5.38: trapezoidal position.
        h = 0.5 * tau
        rx, ry, rz = rx + h * (vx + nvx), ry + h * (vy + nvy), rz + h * (vz + nvz)
        vx, vy, vz = nvx, nvy, nvz
        # Groves eq. 5.73: C_new = Rz(w_ie tau)^T C_old exp([alpha x]).
        m00 = c00 * e00 + c01 * e10 + c02 * e20
        m01 = c00 * e01 + c01 * e11 + c02 * e21
        m02 = c00 * e02 + c01 * e12 + c02 * e22
        m10 = c10 * e00 + c11 * e10 + c12 * e20
        m11 = c10 * e01 + c11 * e11 + c12 * e21
        m12 = c10 * e02 + c11 * e12 + c12 * e22
        c20, c21, c22 = (
            c20 * e00 + c21 * e10 + c22 * e20,
            c20 * e01 + c21 * e11 + c22 * e21,
            c20 * e02 + c21 * e12 + c22 * e22,
        )
        c00, c01, c02 = ce * m00 + se * m10, ce * m01 + se * m11, ce * m02 + se * m12
        c10, c11, c12 = ce * m10 - se * m00, ce * m11 - se * m01, ce * m12 - se * m02
        out.append((rx, ry, rz, vx, vy, vz, c00, c01, c02, c10, c11, c12, c20, c21, c22))
    return out


def mechanise(state: NavState, f_ib_b: ArrayLike, w_ib_b: ArrayLike, t: float) -> NavState:
    """Advance the navigation state to time ``t`` with one IMU sample (:func:`_advance`).

    Parameters
    ----------
    state : NavState
        Solution at the previous sample time.
    f_ib_b : array_like, shape (3,)
        Mean specific force over the interval, body frame, m/s^2 (bias-corrected).
    w_ib_b : array_like, shape (3,)
        Mean angular rate over the interval, body frame, rad/s (bias-corrected).
    t : float
        Time of the sample, s.

    Returns
    -------
    NavState
        Solution at ``t``.
    """
    x0 = (*state.r_e.tolist(), *state.v_e.tolist(), *state.C_b_e.reshape(9).tolist())
    x = _advance([_increment(float(t - state.t), _floats3(f_ib_b), _floats3(w_ib_b))], x0)[0]
    return NavState(t, np.array(x[0:3]), np.array(x[3:6]), np.array(x[6:15]).reshape(3, 3))


def _attitudes(C0: NDArray, tau: NDArray, E: NDArray) -> NDArray:
    """Groves eq. 5.73 over a block at once: the attitude before and after each sample.

    The step ``C_k = Rz(w_ie tau_k)^T C_{k-1} E_k`` unrolls to
    ``C_k = Rz(w_ie (t_k - t_0))^T C_0 E_1 ... E_k`` (rotations about the
    Earth's axis commute); the prefix products ``E_1 ... E_k`` are a
    log2(N)-step scan of batched 3x3 products, ``C_0`` multiplied in first.

    Parameters
    ----------
    C0 : ndarray, shape (3, 3)
        Attitude before the first sample, body to ECEF.
    tau : ndarray, shape (N,)
        Intervals, s.
    E : ndarray, shape (N, 3, 3)
        Body attitude increments ``exp([alpha x])`` (eq. 5.73); overwritten.

    Returns
    -------
    ndarray, shape (N + 1, 3, 3)
        ``C_b_e`` before the first sample, then after each.
    """
    n, d = len(tau), 1
    M = E
    M[0] = C0 @ M[0]
    while d < n:  # (Hillis-Steele scan: M[k] becomes M[k - 2d + 1] ... M[k], C0 in front from M[0])
        M[d:] = M[:-d] @ M[d:]
        d *= 2
    theta = OMEGA_IE * np.cumsum(tau)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    C = np.empty((n + 1, 3, 3))
    C[0] = C0
    C[1:, 0] = c * M[:, 0] + s * M[:, 1]
    C[1:, 1] = c * M[:, 1] - s * M[:, 0]
    C[1:, 2] = M[:, 2]
    return C


def _velocities_positions(
    r0: NDArray, v0: NDArray, tau: NDArray, f_ib_e: NDArray
) -> tuple[NDArray, NDArray]:
    """Groves eq. 5.36 and 5.38 over a block at once.

    The step ``v_k = v_{k-1} + (f_ib_e_k + g(r_{k-1}) - 2 Omega_ie v_{k-1}) tau_k``
    is linear in ``v`` but for gravity. With ``z = v_x + i v_y`` the Coriolis
    term is ``-2 i w_ie z``, so ``z_k = lambda_k z_{k-1} + b_k tau_k``,
    ``lambda_k = 1 - 2 i w_ie tau_k``, and
    ``z_k = Lambda_k (z_0 + sum_j b_j tau_j / Lambda_j)`` with the prefix
    products ``Lambda_k = lambda_1 ... lambda_k``; ``v_z`` and the trapezoidal
    positions ``r_k = r_{k-1} + (v_{k-1} + v_k) tau_k / 2`` are cumulative sums.
    Gravity is taken at the previous pass's positions (the first pass: ``r0``);
    a pass shrinks its error by about ``mu T^2 / r^3`` over the block's length
    ``T`` (5e-6 for a second), and the passes end once the next could not move
    a position by a nanometre.

    Parameters
    ----------
    r0, v0 : ndarray, shape (3,)
        ECEF position (m) and velocity (m/s) before the first sample.
    tau : ndarray, shape (N,)
        Intervals, s.
    f_ib_e : ndarray, shape (N, 3)
        Specific force resolved in ECEF over each interval, m/s^2 (eq. 5.84-5.85).

    Returns
    -------
    r_e, v_e : ndarray, shape (N + 1, 3)
        Before the first sample, then after each.
    """
    n = len(tau)
    Lambda = np.cumprod(1.0 - (2.0j * OMEGA_IE) * tau)
    T = float(np.sum(tau))
    contraction = 3.0 * MU / float(r0 @ r0) ** 1.5 * T * T  # (>= the gradient's norm times T^2 / 2)
    v_e, dr = np.empty((n + 1, 3)), np.empty((n + 1, 3))
    v_e[0], dr[0] = v0, r0
    g = gravity_ecef(r0)
    r_e = None
    for _ in range(_PASSES):
        a = (f_ib_e + g) * tau[:, None]
        z = Lambda * (complex(v0[0], v0[1]) + np.cumsum((a[:, 0] + 1j * a[:, 1]) / Lambda))
        v_e[1:, 0], v_e[1:, 1] = z.real, z.imag
        v_e[1:, 2] = v0[2] + np.cumsum(a[:, 2])
        dr[1:] = (0.5 * tau)[:, None] * (v_e[:-1] + v_e[1:])
        r_last, r_e = r_e, np.cumsum(dr, axis=0)
        if r_last is not None and contraction * np.abs(r_e - r_last).max() < _CONVERGED:
            break
        g = gravity_ecef(r_e[:-1])
    return r_e, v_e


def _advance_block(tau: NDArray, f: NDArray, w: NDArray, r0: NDArray, v0: NDArray, C0: NDArray) -> NDArray:
    """:func:`_advance` of a block with numpy: eq. 5.73 by a scan, eq. 5.36-5.38 by fixed-point passes.

    Agrees with the step by step recursion to rounding (``test/test_blocks.py``).
    Arguments as :func:`_increments` takes them, and the state before the first
    sample; returns ``(N, 15)``: ``(r_e, v_e, C_b_e row-major)`` after each sample.
    """
    cols = _terms(tau, (f[:, 0], f[:, 1], f[:, 2]), (w[:, 0], w[:, 1], w[:, 2]), _rodrigues_coefficients)
    T = np.stack(cols[4:], axis=-1)  # C_b_bbar f (3), then E row-major (9)
    C = _attitudes(C0, tau, T[:, 3:].reshape(-1, 3, 3))
    # Groves eq. 5.84-5.85: f_ib_e = C_old C_b_bbar f - tau/2 Omega_ie C_old f.
    C_old = C[:-1]
    f_ib_e = np.einsum("nij,nj->ni", C_old, T[:, :3])
    o = np.einsum("nij,nj->ni", C_old[:, :2], f)
    half_w_tau = 0.5 * OMEGA_IE * tau
    f_ib_e[:, 0] += half_w_tau * o[:, 1]
    f_ib_e[:, 1] -= half_w_tau * o[:, 0]
    r_e, v_e = _velocities_positions(r0, v0, tau, f_ib_e)
    return np.concatenate([r_e[1:], v_e[1:], C[1:].reshape(-1, 9)], axis=1)


def integrate(
    state: NavState, t: ArrayLike, f_ib_b: ArrayLike, w_ib_b: ArrayLike
) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`mechanise` over a sequence of samples in one call, no state objects between the steps.

    Fewer than :data:`BLOCK_INTEGRATE` samples are stepped in floats
    (:func:`_advance`: bit-identical to chaining :func:`mechanise`); more, in
    pieces of up to :data:`BLOCK_MAX` with numpy (:func:`_advance_block`:
    the same to rounding, about 1e-9 m). ``test/test_blocks.py`` checks both.

    Parameters
    ----------
    state : NavState
        Initial solution, at a time before ``t[0]``.
    t : array_like, shape (N,)
        Sample times, s, increasing.
    f_ib_b, w_ib_b : array_like, shape (N, 3)
        Bias-corrected mean specific force (m/s^2) and angular rate (rad/s), body frame.

    Returns
    -------
    r_e, v_e : ndarray, shape (N, 3)
        Position (m) and velocity (m/s) in ECEF after each sample.
    C_b_e : ndarray, shape (N, 3, 3)
        Attitude after each sample.
    """
    ts = np.asarray(t, float).reshape(-1)
    n = len(ts)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
    fs = np.asarray(f_ib_b, float).reshape(-1, 3)
    ws = np.asarray(w_ib_b, float).reshape(-1, 3)
    tau = np.empty(n)  # (the same floats as tk - t_prev)
    tau[0] = ts[0] - float(state.t)
    np.subtract(ts[1:], ts[:-1], out=tau[1:])
    if n < BLOCK_INTEGRATE:
        x = (*state.r_e.tolist(), *state.v_e.tolist(), *state.C_b_e.reshape(9).tolist())
        steps = _advance(_increments(tau, fs, ws), x)
        a = np.fromiter(chain.from_iterable(steps), float, 15 * n).reshape(n, 15)
    else:
        a = np.empty((n, 15))
        r0, v0, C0 = state.r_e, state.v_e, state.C_b_e
        for i in range(0, n, BLOCK_MAX):
            j = min(i + BLOCK_MAX, n)
            a[i:j] = _advance_block(tau[i:j], fs[i:j], ws[i:j], r0, v0, C0)
            r0, v0, C0 = a[j - 1, 0:3], a[j - 1, 3:6], a[j - 1, 6:15].reshape(3, 3)
    return a[:, 0:3].copy(), a[:, 3:6].copy(), a[:, 6:15].reshape(-1, 3, 3).copy()


def inverse_mechanise(
    t: ArrayLike, r_e: ArrayLike, v_e: ArrayLike, C_b_e: ArrayLike
) -> tuple[NDArray, NDArray]:
    """IMU output that :func:`mechanise` integrates exactly along a trajectory.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s.
    r_e, v_e : array_like, shape (N, 3)
        ECEF position (m) and velocity (m/s) at each sample time.
    C_b_e : array_like, shape (N, 3, 3)
        Body-to-ECEF attitude at each sample time.

    Returns
    -------
    f_ib_b, w_ib_b : ndarray, shape (N - 1, 3)
        Mean specific force (m/s^2) and angular rate (rad/s) over each interval
        ``(t[k-1], t[k]]``, to be stamped ``t[k]``.
    """
    t = np.asarray(t, dtype=float)
    r_e, v_e, C_b_e = (np.asarray(a, dtype=float) for a in (r_e, v_e, C_b_e))
    tau = np.diff(t)
    C_old, C_new = C_b_e[:-1], C_b_e[1:]
    # Invert eq. 5.73: exp([alpha x]) = C_old^T Rz(w_ie tau) C_new.
    C_inc = np.swapaxes(C_old, -1, -2) @ np.swapaxes(earth_rotation(tau), -1, -2) @ C_new
    alpha = dcm_to_rotvec(C_inc)
    w_ib_b = alpha / tau[:, None]
    # Invert eq. 5.36 for the resolved specific force, then eq. 5.84 for the body one.
    _, C_avg = body_rotation(alpha)
    C_bar = C_old @ C_avg - 0.5 * tau[:, None, None] * (OMEGA_IE_SKEW @ C_old)
    dv = np.diff(v_e, axis=0) / tau[:, None]
    f_ib_e = dv - gravity_ecef(r_e[:-1]) + 2.0 * v_e[:-1] @ OMEGA_IE_SKEW.T
    f_ib_b = np.linalg.solve(C_bar, f_ib_e[..., None])[..., 0]
    return f_ib_b, w_ib_b
