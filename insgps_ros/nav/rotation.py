"""Rotations: skew matrices, rotation vectors, Euler angles, quaternions.

Conventions
-----------
* ``C_b_n`` rotates a vector from frame b to frame n: ``v_n = C_b_n @ v_b``.
* Euler angles are REP-103 roll, pitch, yaw (rad) about x, y, z of a body
  FLU frame relative to a local ENU frame, applied as ``Rz(yaw) Ry(pitch) Rx(roll)``.
* Quaternions are ``[x, y, z, w]`` as in ``geometry_msgs/Quaternion``.

All functions are vectorised over leading dimensions, in numpy alone (scipy's
``Rotation`` took a second to import, on every node's start).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray


def skew(v: ArrayLike) -> NDArray:
    """Skew-symmetric matrix ``[v x]`` such that ``skew(a) @ b == cross(a, b)`` (Groves eq. 2.50)."""
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:  # fast path for the per-sample hot loop
        x, y, z = v.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def rotvec_to_dcm(rv: ArrayLike) -> NDArray:
    """Rotation vector (rad) to direction cosine matrix, Rodrigues' formula (Groves eq. 2.39)."""
    rv = np.asarray(rv, dtype=float)
    v = rv.reshape(-1, 3)
    theta = np.linalg.norm(v, axis=-1)
    small = theta < 1e-4
    t2 = theta * theta
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1 - cos(t))/t^2, with their series below 1e-4 rad (errors < 1e-17).
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew(v) if v.shape[0] != 1 else skew(v[0])[None]
    C = np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)
    return C.reshape((*rv.shape[:-1], 3, 3))


def dcm_to_rotvec(C: ArrayLike) -> NDArray:
    """Direction cosine matrix to rotation vector, rad, angle in [0, pi] (inverse of ``rotvec_to_dcm``)."""
    C = np.asarray(C, dtype=float)
    if C.shape == (3, 3):  # one matrix (the filter's per-propagation motion history): plain floats
        x, y, z, w1 = dcm_to_quat_rows(C.tolist())
        s1 = math.sqrt(x * x + y * y + z * z)
        k = 2.0 / w1 if s1 < 1e-8 else 2.0 * math.atan2(s1, w1) / s1
        return np.array((x * k, y * k, z * k))
    q = _quats(C.reshape(-1, 3, 3))  # w >= 0
    v, w = q[:, :3], q[:, 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    # angle / sin(angle / 2), with its series for small angles (w ~ 1).
    scale = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, s))
    return (v * scale[:, None]).reshape((*C.shape[:-2], 3))


def euler_to_dcm(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> NDArray:
    """REP-103 roll, pitch, yaw (rad) to ``C_b_n`` (body FLU to ENU): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    rpy = np.stack(np.broadcast_arrays(roll, pitch, yaw), axis=-1).astype(float)
    cr, cp, cy = np.cos(rpy[..., 0]), np.cos(rpy[..., 1]), np.cos(rpy[..., 2])
    sr, sp, sy = np.sin(rpy[..., 0]), np.sin(rpy[..., 1]), np.sin(rpy[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def dcm_to_euler(C_b_n: ArrayLike) -> NDArray:
    """``C_b_n`` (body FLU to ENU) to REP-103 ``[roll, pitch, yaw]``, rad, shape (..., 3)."""
    C = np.asarray(C_b_n, dtype=float)
    roll = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    pitch = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def dcm_to_quat_rows(rows: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """:func:`dcm_to_quat` of one matrix given as three rows of floats; returns ``(x, y, z, w)``."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = rows
    tr = c00 + c11 + c22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        x, y, z, w = (c21 - c12) / s, (c02 - c20) / s, (c10 - c01) / s, 0.25 * s
    elif c00 > c11 and c00 > c22:
        s = 2.0 * math.sqrt(1.0 + c00 - c11 - c22)
        x, y, z, w = 0.25 * s, (c01 + c10) / s, (c02 + c20) / s, (c21 - c12) / s
    elif c11 > c22:
        s = 2.0 * math.sqrt(1.0 + c11 - c00 - c22)
        x, y, z, w = (c01 + c10) / s, 0.25 * s, (c12 + c21) / s, (c02 - c20) / s
    else:
        s = 2.0 * math.sqrt(1.0 + c22 - c00 - c11)
        x, y, z, w = (c02 + c20) / s, (c12 + c21) / s, 0.25 * s, (c10 - c01) / s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        n = -n
    return x / n, y / n, z / n, w / n


def dcm_to_quat(C: ArrayLike) -> NDArray:
    """Direction cosine matrix to quaternion ``[x, y, z, w]`` with ``w >= 0`` (Shepperd's method)."""
    C = np.asarray(C, dtype=float)
    if C.ndim == 2:  # fast path for the per-message hot loop
        return np.array(dcm_to_quat_rows(C.tolist()))
    return _quats(C.reshape(-1, 3, 3)).reshape((*C.shape[:-2], 4))


def _quats(C: NDArray) -> NDArray:
    """Shepperd's method over a stack of matrices, shape (N, 3, 3) -> (N, 4) ``[x, y, z, w]``, ``w >= 0``."""
    c00, c11, c22 = C[:, 0, 0], C[:, 1, 1], C[:, 2, 2]
    tr = c00 + c11 + c22
    # The largest of 4w^2, 4x^2, 4y^2, 4z^2 (each 1 +- the diagonal terms) gives a stable division.
    cand = np.stack([1.0 + tr, 1.0 + c00 - c11 - c22, 1.0 + c11 - c00 - c22, 1.0 + c22 - c00 - c11], axis=-1)
    k = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-300))
    d21, d02, d10 = C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0], C[:, 1, 0] - C[:, 0, 1]
    s01, s02, s12 = C[:, 0, 1] + C[:, 1, 0], C[:, 0, 2] + C[:, 2, 0], C[:, 1, 2] + C[:, 2, 1]
    # The four candidates (rows: branch, x, y, z, w), the branch of each matrix picked at once.
    cand_q = np.array(
        (
            (d21 / s, d02 / s, d10 / s, 0.25 * s),
            (0.25 * s, s01 / s, s02 / s, d21 / s),
            (s01 / s, 0.25 * s, s12 / s, d02 / s),
            (s02 / s, s12 / s, 0.25 * s, d10 / s),
        )
    )  # (4, 4, N)
    q = cand_q[k, :, np.arange(len(k))]  # (N, 4)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:] < 0.0, -1.0, 1.0)
    return q


def quat_to_dcm(q: ArrayLike) -> NDArray:
    """Quaternion ``[x, y, z, w]`` (normalised here) to direction cosine matrix."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:  # fast path for the per-message hot loop
        x, y, z, w = (q / math.sqrt(q @ q)).tolist()
        return np.array(
            [
                [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
                [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
            ]
        )
    u = q.reshape(-1, 4) / np.linalg.norm(q.reshape(-1, 4), axis=-1, keepdims=True)
    x, y, z, w = u[:, 0], u[:, 1], u[:, 2], u[:, 3]
    rows = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
    C = np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)
    return C.reshape((*q.shape[:-1], 3, 3))


def orthonormalise(C: ArrayLike) -> NDArray:
    """Nearest rotation matrix to ``C`` (polar decomposition via SVD)."""
    U, _, Vt = np.linalg.svd(np.asarray(C, dtype=float))
    return U @ Vt


def wrap_angle(a: ArrayLike) -> NDArray:
    """Wrap angles to [-pi, pi), rad."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def quat_mul_small(
    q: tuple[float, float, float, float], ax: float, ay: float, az: float
) -> tuple[float, float, float, float]:
    """``q (x) (1, a)`` normalised: a body rotation by the small angle ``2 a`` (rad)."""
    w, x, y, z = q
    w, x, y, z = (
        w - x * ax - y * ay - z * az,
        x + w * ax + y * az - z * ay,
        y + w * ay + z * ax - x * az,
        z + w * az + x * ay - y * ax,
    )
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * n, x * n, y * n, z * n)
