"""Post-processing of a recorded bag: a Rauch-Tung-Striebel smoother for the closed-loop filter.

``insgps replay BAG --out OUT --smooth`` runs the forward filter as usual, then
this module's backward pass and a second pass over ``/imu/data``, and writes
``/odometry/smoothed`` and ``/gps/smoothed`` into the same output bag: same
types, frames, stamps (every sample the forward filter publishes) and
covariance layout as ``/odometry/filtered`` and ``/gps/filtered``.

Formulation
-----------
The forward filter is closed-loop (:mod:`insgps_ros.nav.ekf`): at every accepted
update its INS-error estimate is fed back into the nominal solution and the
bias estimates, and reset to zero. Each epoch's error state therefore refers
to a different nominal, and a textbook RTS pass over the recorded ``x`` would
combine numbers that describe different quantities (after the feedback they
are all zero). The backward pass works instead with the error of one
well-defined nominal per epoch and carries the reset as the known,
deterministic shift it is (RTS fixed-interval smoother: Rauch, Tung &
Striebel, AIAA J. 3(8), 1965; Brown & Hwang, *Introduction to Random Signals
and Applied Kalman Filtering*, 4th ed., 2012, section 6.2 "Discrete
fixed-interval smoothing"; Groves, *Principles of GNSS, Inertial, and
Multisensor Integrated Navigation Systems*, 2nd ed., 2013: Kalman filter-based
smoothing in ch. 3, closed-loop correction of the INS in section 14.1,
eq. 14.7-14.10). Errors are *estimate minus truth*, ``psi`` as in
:mod:`insgps_ros.nav.error_model`.

* ``e_k``: error of the nominal the filter held at epoch ``k`` before the
  feedback (``nav_k``, biases ``b_k``) and of the GNSS error states. The
  forward filter's estimate after the update is ``x_k^+``, covariance ``P_k^+``.
* The feedback subtracts ``u_k = [x_k^+[:15], 0]``: the corrected nominal
  ``nav_k^+ = correct_nav(nav_k, x_k^+)``, ``b_k^+ = b_k - x_k^+[BA, BG]`` has
  the error ``e~_k = e_k - u_k``, estimated by ``x~_k = x_k^+ - u_k`` (INS part
  zero, GNSS part kept), still with covariance ``P_k^+``.
* Propagation from the corrected nominal: ``e_{k+1} = Phi_{k+1} e~_k + w_k``,
  so ``x_{k+1}^- = Phi_{k+1} x~_k`` and ``P_{k+1}^- = Phi_{k+1} P_k^+
  Phi_{k+1}^T + Q_k`` (both recorded, :class:`~insgps_ros.graph.fusion.EpochRecord`).

Backward pass, from ``s~_N = x~_N``, ``P^s_N = P_N^+`` at the last epoch::

    C_k     = P_k^+ Phi_{k+1}^T (P_{k+1}^-)^-1
    s_{k+1} = s~_{k+1} + u_{k+1}             smoothed error of the pre-feedback nav_{k+1}
    s~_k    = x~_k + C_k (s_{k+1} - x_{k+1}^-)
    P^s_k   = P_k^+ + C_k (P^s_{k+1} - P_{k+1}^-) C_k^T
            = (I - C_k Phi) P_k^+ (I - C_k Phi)^T + C_k (Q_k + P^s_{k+1}) C_k^T

(the second form, with ``Q_k = P_{k+1}^- - Phi P_k^+ Phi^T``, is a sum of
positive semi-definite terms and is the one computed; ``(P^-)^-1`` is applied
by a solve after scaling ``P^-`` to unit diagonal). The smoothed total state
at epoch ``k`` is ``correct_nav(nav_k^+, s~_k)`` with biases ``b_k^+ -
s~_k[BA, BG]``. At the last epoch it is the forward solution. For a linear
system this is exactly the RTS smoother of the total state
(``test/test_smoother.py`` checks it against one).

With scale-factor (and gyro misalignment) states the feedback ``u_k`` also
holds them (they are fed back to the INS like the biases, :func:`_x_tilde`), each
record carries the estimates the INS used, and the re-integration compensates the
IMU with the smoothed ones (``(x - b) / (1 + s)``, or ``(I + M_g)^-1`` for the gyros).

Between epochs (IMU rate)
-------------------------
The same recursion applied to a time ``t`` in ``(t_k, t_{k+1})`` with no
measurement gives the smoothed error and covariance of the forward nominal
there: with ``A = Phi(t, t_k)``, ``Pp = A P_k^+ A^T + Q(t, t_k)`` (the forward
prediction) and ``B = Phi_{k+1} A^-1``::

    C(t)   = Pp B^T (P_{k+1}^-)^-1
    s(t)   = A x~_k + C(t) (s_{k+1} - x_{k+1}^-)
    P^s(t) = Pp + C(t) (P^s_{k+1} - P_{k+1}^-) C(t)^T

The second pass re-integrates the IMU (mechanisation of
:mod:`insgps_ros.nav.strapdown`, bias-corrected with the smoothed biases)
from each smoothed epoch state to the next. That trajectory already carries
``A s~_k``; the remaining smoothed correction ``s(t) - A s~_k`` (the
smoothed process noise, zero at ``t_k``) is removed from it, and the small
closure error left at ``t_{k+1}`` (nonlinearity, and the covariance grid of
the forward pass around rejected fixes) is spread linearly in time, so the
output meets the next smoothed epoch state exactly (harbour_patrol: a 0.33 m
closure after the 30 s outage in a turn, 0.5 mm of it left to spread).
``A`` and ``Pp`` come from an :class:`~insgps_ros.nav.ekf.ErrorStateEKF`
configured like the forward one and driven along the re-integrated trajectory; ``C(t)``,
``s(t)`` and ``P^s(t)`` are evaluated at its propagation nodes (every
``filter.propagation_interval``) and interpolated linearly between them,
which keeps the covariance of the outages' middle (the largest) instead of
the straight line between two epochs' covariances. No output before the
first epoch (the filter was not aligned); after the last epoch the pass
reproduces the forward filter (smoothed = filtered there, same state and
same covariance propagation). At an epoch's own sample the forward filter
may have published its prediction (a fix fused when it arrived, after the
sample); the smoother gives the smoothed state there. A position
re-initialisation or a restart of the forward filter starts a new segment,
and so does any change of the filter between two epochs that was not
recorded (seen as ``Q_k`` not positive semi-definite, :data:`Q_CONSISTENCY`):
each segment is smoothed on its own, and the output jumps to the next
segment at its first epoch.

Memory
------
The forward pass stores per epoch (alignment and every accepted fix), in
float64: stamp, segment, nominal position, velocity and attitude, biases,
``x^-``, ``x^+``, the upper triangles of ``P^-`` and ``P^+``, and ``Phi``:
5800 bytes with the 18 states of correlated GNSS errors (4144 with 15). The
backward pass adds 1665 bytes per epoch (1209 with 15): ``s~``, ``s - x^-``,
the upper triangle of ``P^s`` and a flag. Epochs are kept in memory up to
:data:`MAX_IN_MEMORY` (600), then appended to a file in a temporary
directory (next to the output bag in ``insgps replay``) and read back
through ``np.memmap``; the directory is removed at the end. With 1 Hz GNSS
that is 3600 epochs, **26.9 MB of disk per hour** (19.3 MB with 15 states)
whatever the IMU rate, 100 Hz or more (:func:`bytes_per_hour`), and at most
3.5 MB of memory for the buffer. The IMU-rate pass holds only the current
interval between two epochs: 152 bytes per IMU sample and 800 per
propagation node, 23 kB per second of GNSS gap at 100 Hz (0.7 MB for a 30 s
outage).
"""

from __future__ import annotations

import math
import shutil
import tempfile
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.ins import STAMP_TOLERANCE
from insgps_ros.graph.outputs import EpochRecord
from insgps_ros.graph.types import MSGTYPE_NAVSATFIX, MSGTYPE_ODOMETRY, ImuSample
from insgps_ros.nav.ekf import ErrorStateEKF, correct_nav
from insgps_ros.nav.error_model import BA, BG, N_INS_STATES, gyro_compensation
from insgps_ros.nav.imu_model import compensate
from insgps_ros.nav.loosely_coupled import FilterConfig
from insgps_ros.nav.rotation import dcm_to_rotvec, rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState, integrate, mechanise

if TYPE_CHECKING:
    from insgps_ros.bag import BagWriter
    from insgps_ros.graph.frames import MapFrame

__all__ = [
    "MAX_IN_MEMORY",
    "SMOOTHED_TOPICS",
    "EpochStore",
    "SmoothedState",
    "bytes_per_epoch",
    "bytes_per_hour",
    "rts_backward",
    "smooth_into_bag",
    "smoothed_states",
]

#: Output topics of the smoother: name -> (type, offered QoS), as the forward ones.
SMOOTHED_TOPICS: dict[str, tuple[str, str]] = {
    "/odometry/smoothed": (MSGTYPE_ODOMETRY, "reliable"),
    "/gps/smoothed": (MSGTYPE_NAVSATFIX, "reliable"),
}
#: Epochs kept in memory before the store spills to disk.
MAX_IN_MEMORY = 600
_TOL = STAMP_TOLERANCE
_N_NAV = 9  # [dr, dv, psi]: the part of the covariance the outputs carry


# ------------------------------------------------------------------------------------------------
# Compact storage of the forward pass
# ------------------------------------------------------------------------------------------------
def _n_tri(n: int) -> int:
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


class _Tri:
    """Packing of symmetric ``n x n`` matrices as their upper triangles."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.iu = np.triu_indices(n)

    def pack(self, P: NDArray) -> NDArray:
        return P[self.iu]

    def unpack(self, p: NDArray) -> NDArray:
        P = np.empty((self.n, self.n))
        P[self.iu] = p
        P.T[self.iu] = p
        return P


class EpochStore:
    """The forward pass's epochs, compact, spilled to disk beyond ``max_in_memory``.

    Callable with an :class:`~insgps_ros.graph.fusion.EpochRecord`: set it (or a
    function calling it) as :attr:`FusionComponent.recorder`. Use as a context
    manager, or call :meth:`close`, to remove the temporary files.

    Parameters
    ----------
    workdir : str or Path, optional
        Where the temporary directory goes (default: the system's).
    max_in_memory : int, optional
        Epochs buffered in memory before they are appended to the file
        (default :data:`MAX_IN_MEMORY`).
    segment : callable, optional
        Returns a key that changes when the forward filter's state stops
        following from its previous epoch (position re-initialisation,
        restart); a change (or a stamp going back) starts a new segment,
        smoothed on its own.
    """

    def __init__(
        self,
        workdir: str | Path | None = None,
        max_in_memory: int | None = None,
        segment: Callable[[], Any] | None = None,
    ) -> None:
        self.workdir = None if workdir is None else Path(workdir)
        self.max_in_memory = max(1, int(MAX_IN_MEMORY if max_in_memory is None else max_in_memory))
        self.n: int | None = None
        self.n_gm = 0
        self._segment_key = segment
        self._key: Any = None
        self._segment = -1
        self._last_t = -math.inf
        self._buf: NDArray | None = None
        self._fill = 0
        self._count = 0
        self._dir: Path | None = None
        self._file: Any = None
        self._tri: _Tri | None = None
        self._records: NDArray | None = None
        self._cleanup: weakref.finalize | None = None

    # -- writing

    def __call__(self, rec: EpochRecord) -> None:
        """Append one epoch."""
        if self._records is not None:
            raise RuntimeError("EpochStore: records() was called; the store is closed for appending")
        n = len(rec.x_plus)
        n_gm = int(getattr(rec, "n_gm", 0))
        if self.n is None:
            self.n = n
            self.n_gm = n_gm
            self._tri = _Tri(n)
            self._buf = np.zeros(self.max_in_memory, record_dtype(n, n_gm))
        elif n != self.n:
            raise ValueError(f"EpochStore: epoch with {n} states after epochs with {self.n}")
        assert self._buf is not None and self._tri is not None
        key = self._segment_key() if self._segment_key is not None else None
        if self._count == 0 or key != self._key or rec.t < self._last_t - _TOL:
            self._segment += 1
        self._key, self._last_t = key, rec.t
        row = self._buf[self._fill]
        row["t"] = rec.t
        row["segment"] = self._segment
        row["r"], row["v"], row["C"] = rec.nav.r_e, rec.nav.v_e, rec.nav.C_b_e
        row["b_a"], row["b_g"] = rec.b_a, rec.b_g
        if has_scale_states(n - n_gm):
            row["s_a"] = np.zeros(3) if rec.s_a is None else rec.s_a
            row["s_g"] = np.zeros(3) if rec.s_g is None else rec.s_g
        if scale_states(n - n_gm) == 12:
            row["m_g"] = np.zeros(6) if rec.m_g is None else rec.m_g
        row["x_minus"], row["x_plus"] = rec.x_minus, rec.x_plus
        row["P_minus"], row["P_plus"] = self._tri.pack(rec.P_minus), self._tri.pack(rec.P_plus)
        row["Phi"] = rec.Phi
        self._fill += 1
        self._count += 1
        if self._fill == len(self._buf):
            self._spill()

    def _spill(self) -> None:
        assert self._buf is not None
        if self._file is None:
            self._dir = Path(tempfile.mkdtemp(prefix=".insgps_smooth_", dir=self.workdir))
            # Removed by close(), or when the store is collected (an exception ended the replay).
            self._cleanup = weakref.finalize(self, shutil.rmtree, self._dir, True)
            self._file = (self._dir / "epochs.bin").open("ab")
        self._buf[: self._fill].tofile(self._file)
        self._fill = 0

    def __len__(self) -> int:
        return self._count

    @property
    def spilled(self) -> bool:
        """True if the epochs went to disk."""
        return self._dir is not None

    # -- reading

    def records(self) -> NDArray:
        """All epochs in order (a read-only memmap once spilled); no more appending after this."""
        if self._records is not None:
            return self._records
        if self._count == 0 or self.n is None:
            self._records = np.zeros(0, record_dtype(N_INS_STATES))
        elif self._file is None:
            assert self._buf is not None
            self._records = self._buf[: self._fill]
        else:
            if self._fill:
                self._spill()
            self._file.close()
            assert self._dir is not None
            self._records = np.memmap(
                self._dir / "epochs.bin", record_dtype(self.n, self.n_gm), mode="r", shape=(self._count,)
            )
        return self._records

    def allocate_smoothed(self) -> NDArray:
        """Array for the backward pass's results (a memmap next to the records once spilled)."""
        n = self.n or N_INS_STATES
        if self._dir is None:
            return np.zeros(self._count, smoothed_dtype(n))
        return np.lib.format.open_memmap(
            self._dir / "smoothed.npy", mode="w+", dtype=smoothed_dtype(n), shape=(self._count,)
        )

    def close(self) -> None:
        """Remove the temporary files. Idempotent."""
        if self._file is not None and not self._file.closed:
            self._file.close()
        self._records = None
        self._buf = None
        if self._cleanup is not None:
            self._cleanup()  # rmtree, once
        self._dir = None

    def __enter__(self) -> EpochStore:
        return self

    def __exit__(self, *exc: object) -> bool:
        self.close()
        return False


# ------------------------------------------------------------------------------------------------
# Backward pass
# ------------------------------------------------------------------------------------------------
def _gain(P_pred: NDArray, Phi: NDArray, P: NDArray) -> NDArray:
    """``C = P Phi^T P_pred^-1`` by a solve, ``P_pred`` scaled to unit diagonal first (P symmetric)."""
    d = np.sqrt(np.diag(P_pred))
    R = P_pred / np.outer(d, d)
    Ct = np.linalg.solve(R, (Phi @ P) / d[:, None]) / d[:, None]
    return Ct.T


def _smoothed_cov(P: NDArray, Phi: NDArray, C: NDArray, P_pred: NDArray, P_s_next: NDArray) -> NDArray:
    """``P + C (P^s_next - P_pred) C^T`` as ``(I - C Phi) P (I - C Phi)^T + C (Q + P^s_next) C^T``."""
    Q = P_pred - Phi @ P @ Phi.T
    IC = np.eye(len(P)) - C @ Phi
    P_s = IC @ P @ IC.T + C @ (0.5 * (Q + Q.T) + P_s_next) @ C.T
    return 0.5 * (P_s + P_s.T)


def _x_tilde(x_plus: NDArray, n_gm: int = 0) -> NDArray:
    """The error estimate of the corrected nominal: ``x^+`` with the fed-back INS part zeroed.

    The scale-factor states (the last six, if any) are fed back too.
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
    """The backward (RTS) pass over the forward epochs (module docstring).

    Parameters
    ----------
    records : ndarray of :func:`record_dtype`
        The forward epochs in time order (:meth:`EpochStore.records`).
    out : ndarray of :func:`smoothed_dtype`, optional
        Where to write (:meth:`EpochStore.allocate_smoothed`); allocated if None.

    Returns
    -------
    ndarray of :func:`smoothed_dtype`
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
    tri = _Tri(n)
    s_t = np.zeros(n)
    P_s = np.zeros((n, n))
    for k in range(N - 1, -1, -1):
        cur = records[k]
        x_t = _x_tilde(cur["x_plus"], n_gm)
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
            d_next = s_next - nxt["x_minus"]
            C = _gain(P_minus, Phi, P_plus)
            s_t = x_t + C @ d_next
            P_s = _smoothed_cov(P_plus, Phi, C, P_minus, P_s)
        row = out[k]
        row["t"], row["s"], row["d_next"], row["P"] = cur["t"], s_t, d_next, tri.pack(P_s)
        row["linked"] = linked
    return out


# ------------------------------------------------------------------------------------------------
# IMU-rate pass
# ------------------------------------------------------------------------------------------------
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
        self.tri = _Tri(self.n)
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
        """True if epoch ``k + 1`` follows from epoch ``k`` (smoothed together, :func:`rts_backward`)."""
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
                np.array(self.S[k]["s"]) - _x_tilde(self.R[k]["x_plus"], self.n_gm),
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
        C = _gain(P_minus, B, Pp)
        P_s = _smoothed_cov(Pp, B, C, P_minus, P_s_next)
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
    """The smoothed solution at every IMU sample from the first epoch on (module docstring).

    Parameters
    ----------
    records : ndarray of :func:`record_dtype`
        Forward epochs (:meth:`EpochStore.records`).
    smoothed : ndarray of :func:`smoothed_dtype`
        Their backward pass (:func:`rts_backward`).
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


# ------------------------------------------------------------------------------------------------
# Into the output bag
# ------------------------------------------------------------------------------------------------
#: Smoothed states encoded and written at once (templates over arrays: :mod:`insgps_ros.graph.blocks`).
_WRITE = 2000


def _median_interval(times: Iterable[float]) -> float:
    t = np.array(list(times))
    return float(np.median(np.diff(t))) if len(t) >= 2 else 0.01


def smooth_into_bag(
    writer: BagWriter,
    bag: str | Path,
    store: EpochStore,
    config: FilterConfig,
    map_frame: MapFrame,
    values: Mapping[str, Any],
    progress: Callable[[float], None] | None = None,
) -> int:
    """Backward pass, then the IMU-rate pass over ``bag``'s IMU topic, written to ``writer``.

    Parameters
    ----------
    writer : BagWriter
        The open output bag, with :data:`SMOOTHED_TOPICS` added.
    bag : str or Path
        The input bag (its IMU samples are read again).
    store : EpochStore
        The forward pass's epochs.
    config : FilterConfig
        The forward filter's configuration (``FusionComponent.config``).
    map_frame : MapFrame
        The ``map`` frame of ``/odometry/filtered`` (``FusionComponent.map``).
    values : mapping
        The fusion's parameters: ``imu_topic``, frames, IMU screening and mounting.
    progress : callable, optional
        Called with the fraction of IMU samples done.

    Returns
    -------
    int
        Smoothed states written (0 if the filter never aligned).
    """
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.blocks import Encoder, imu_samples_from_cdr
    from insgps_ros.graph.inputs import LOOP, OK, ImuGate, Mounting
    from insgps_ros.graph.outputs import FusedRun
    from insgps_ros.graph.types import SERVICE_GPS

    if len(store) == 0:
        return 0
    records = store.records()
    smoothed = rts_backward(records, store.allocate_smoothed())
    imu_topic = str(values["imu_topic"])
    base, frame = str(values["base_frame"]), str(values["map_frame"])
    gate = ImuGate(float(values["imu.loop_threshold"]), float(values["imu.gap_warning"]))
    mounting = Mounting.from_rpy_deg(values["imu.mounting_rpy"])
    rotate = None if mounting.identity else mounting.apply  # (checked once, not per sample)
    t_first = float(records[0]["t"])
    recent: deque[float] = deque(maxlen=20)  # the forward filter's IMU interval: at its alignment
    density = config.noise.gyroscope_noise_density
    encoder = Encoder()
    out: list[SmoothedState] = []  # (encoded and written a block at a time)
    gyro_sigma = math.nan

    def write() -> None:
        t = [st.t for st in out]
        r, v, C = (np.array([getattr(st.nav, k) for st in out]) for k in ("r_e", "v_e", "C_b_e"))
        run = FusedRun(
            t, r, v, C, np.array([st.w_ib_b for st in out]), [st.P for st in out], np.arange(len(out)),
            gyro_sigma, map_frame, SERVICE_GPS, base, frame,
        )  # fmt: skip
        for ns, odom, fix in encoder.fused([run]):
            writer.write_block("/odometry/smoothed", ns, odom)  # (odom_to_cdr of map_frame.odom's bytes)
            writer.write_block("/gps/smoothed", ns, fix)  # (of nav_to_fix's)
        out.clear()

    written = 0
    with BagReader(bag) as reader:
        total = max(reader.message_count(imu_topic), 1)

        def samples() -> Iterator[ImuSample | None]:
            done = 0
            for block in reader.record_blocks([imu_topic]):
                for s in imu_samples_from_cdr([block.record(i) for i in range(len(block))]):
                    verdict = gate.check(s)
                    if verdict == LOOP:  # the forward filter restarts and takes this sample as its first
                        yield None
                        verdict = OK
                    if verdict == OK:
                        if s.t <= t_first + _TOL:
                            recent.append(s.t)
                        yield s if rotate is None else rotate(s)
                done += len(block)
                if progress is not None:
                    progress(done / total)

        try:
            for st in smoothed_states(records, smoothed, config, samples()):
                if math.isnan(gyro_sigma):
                    gyro_sigma = density / math.sqrt(_median_interval(recent))
                out.append(st)
                written += 1
                if len(out) >= _WRITE:
                    write()
        finally:  # (an interrupted pass keeps what it has smoothed)
            if out:
                write()
    return written
