"""The packed layout of the smoother's epochs: record dtypes, state counts, sizes, triangle packing.

One forward epoch (:func:`record_dtype`: what
:class:`~insgps_ros.smoother.store.EpochStore` keeps of an
:class:`~insgps_ros.graph.outputs.EpochRecord`) and one smoothed epoch
(:func:`smoothed_dtype`: what :func:`~insgps_ros.smoother.rts.rts_backward`
writes) are numpy structured dtypes, float64, in the units and ECEF frame of
:mod:`insgps_ros.nav.error_model` (m, m/s, rad; biases m/s^2 and rad/s). Symmetric
covariances are stored as their upper triangles (:class:`Tri`). The error-state
count of a layout tells which optional states it has (:func:`scale_states`,
:func:`gm_states`); :func:`bytes_per_epoch` and :func:`bytes_per_hour` give the
disk the smoother needs (:mod:`insgps_ros.smoother`, "Memory").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Tri",
    "bytes_per_epoch",
    "bytes_per_hour",
    "gm_states",
    "has_scale_states",
    "record_dtype",
    "scale_states",
    "smoothed_dtype",
]


def _n_tri(n: int) -> int:
    """Elements of the upper triangle of an ``n x n`` matrix."""
    return n * (n + 1) // 2


def scale_states(n: int) -> int:
    """Scale-factor (and gyro misalignment) states in an ``n``-state filter: 0, 6 or 12.

    15 + (3 GNSS) + (6 scale factors (+ 6 gyro misalignments)): the counts are distinct.
    """
    return {21: 6, 24: 6, 27: 12, 30: 12}.get(n, 0)


def has_scale_states(n: int) -> bool:
    """True for the state counts with scale-factor states (15 + 6, or 15 + 3 GNSS + 6; + 6 misalignment)."""
    return scale_states(n) > 0


def gm_states(dtype: np.dtype) -> int:
    """Gauss-Markov bias states (the last six, ``ErrorStateEKF.GA``/``GG``) of a record layout: 0 or 6."""
    return 6 if dtype.names is not None and "gm_states" in dtype.names else 0


def record_dtype(n: int, n_gm: int = 0) -> np.dtype:
    """One forward epoch, packed (``n`` error states; covariances as upper triangles).

    With scale-factor states (:func:`has_scale_states`) also the scale-factor
    estimates the INS used (``s_a``, ``s_g``, fractions).
    """
    m = _n_tri(n)
    scale = [("s_a", "f8", 3), ("s_g", "f8", 3)] if has_scale_states(n - n_gm) else []
    if scale_states(n - n_gm) == 12:
        scale.append(("m_g", "f8", 6))
    if n_gm:
        scale.append(("gm_states", "i1"))  # marker: the last six states are Gauss-Markov biases
    return np.dtype(
        [
            *scale,
            ("t", "f8"),
            ("segment", "i8"),
            ("r", "f8", 3),
            ("v", "f8", 3),
            ("C", "f8", (3, 3)),
            ("b_a", "f8", 3),
            ("b_g", "f8", 3),
            ("x_minus", "f8", n),
            ("x_plus", "f8", n),
            ("P_minus", "f8", m),
            ("P_plus", "f8", m),
            ("Phi", "f8", (n, n)),
        ]
    )


def smoothed_dtype(n: int) -> np.dtype:
    """One smoothed epoch: ``s~_k``, ``d_next = s_{k+1} - x_{k+1}^-``, ``P^s_k``, and ``linked``.

    ``linked`` is false where epoch ``k + 1`` does not follow from ``k`` (the end of
    a segment; ``d_next`` is 0 there).
    """
    return np.dtype(
        [("t", "f8"), ("s", "f8", n), ("d_next", "f8", n), ("P", "f8", _n_tri(n)), ("linked", "?")]
    )


def bytes_per_epoch(n: int = 18) -> int:
    """Disk bytes per epoch, forward record plus backward result."""
    return record_dtype(n).itemsize + smoothed_dtype(n).itemsize


def bytes_per_hour(gnss_rate_hz: float = 1.0, n: int = 18) -> float:
    """Disk bytes per hour of data: one epoch per accepted fix, independent of the IMU rate."""
    return 3600.0 * gnss_rate_hz * bytes_per_epoch(n)


class Tri:
    """Packing of symmetric ``n x n`` matrices (the covariances of a record) as their upper triangles.

    Parameters
    ----------
    n : int
        Size of the matrices (the error states).
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.iu = np.triu_indices(n)

    def pack(self, P: NDArray) -> NDArray:
        """The upper triangle of ``P`` (shape ``(n, n)``), row by row: shape ``(n (n + 1) / 2,)``."""
        return P[self.iu]

    def unpack(self, p: NDArray) -> NDArray:
        """The symmetric ``(n, n)`` matrix of the upper triangle ``p`` (:meth:`pack`'s output), new."""
        P = np.empty((self.n, self.n))
        P[self.iu] = p
        P.T[self.iu] = p
        return P
