"""Post-processing of a recorded bag: a Rauch-Tung-Striebel smoother for the closed-loop filter.

``insgps replay BAG --out OUT --smooth`` runs the forward filter as usual, then
this package's backward pass and a second pass over ``/imu/data``, and writes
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
  Phi_{k+1}^T + Q_k`` (both recorded, :class:`~insgps_ros.graph.outputs.EpochRecord`).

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
holds them (they are fed back to the INS like the biases,
:func:`~insgps_ros.smoother.rts.x_tilde`), each record carries the estimates the
INS used, and the re-integration compensates the IMU with the smoothed ones
(``(x - b) / (1 + s)``, or ``(I + M_g)^-1`` for the gyros).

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

Modules, one job each: :mod:`.layout` (the packed epoch layouts:
:func:`record_dtype`, :func:`smoothed_dtype`, the state counts, the triangle
packing of covariances, :func:`bytes_per_hour`), :mod:`.store` (recording
the forward epochs: :class:`EpochStore`), :mod:`.rts` (the backward pass:
:func:`rts_backward`), :mod:`.imu_pass` (the IMU-rate pass:
:func:`smoothed_states`, :class:`SmoothedState`) and :mod:`.bag` (into the
output bag: :func:`smooth_into_bag`, :data:`SMOOTHED_TOPICS`).
"""

from insgps_ros.smoother.bag import SMOOTHED_TOPICS, smooth_into_bag
from insgps_ros.smoother.imu_pass import SmoothedState, smoothed_states
from insgps_ros.smoother.layout import (
    bytes_per_epoch,
    bytes_per_hour,
    gm_states,
    has_scale_states,
    record_dtype,
    scale_states,
    smoothed_dtype,
)
from insgps_ros.smoother.rts import Q_CONSISTENCY, rts_backward
from insgps_ros.smoother.store import MAX_IN_MEMORY, EpochStore

__all__ = [
    "MAX_IN_MEMORY",
    "Q_CONSISTENCY",
    "SMOOTHED_TOPICS",
    "EpochStore",
    "SmoothedState",
    "bytes_per_epoch",
    "bytes_per_hour",
    "gm_states",
    "has_scale_states",
    "record_dtype",
    "rts_backward",
    "scale_states",
    "smooth_into_bag",
    "smoothed_dtype",
    "smoothed_states",
]
