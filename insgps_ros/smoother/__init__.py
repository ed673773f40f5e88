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
:mod:`insgps_ros.nav.ekf`.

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
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from insgps_ros.graph.ins import STAMP_TOLERANCE
from insgps_ros.graph.types import MSGTYPE_NAVSATFIX, MSGTYPE_ODOMETRY, ImuSample
from insgps_ros.nav.loosely_coupled import FilterConfig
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

if TYPE_CHECKING:
    from insgps_ros.bag import BagWriter
    from insgps_ros.graph.frames import MapFrame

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

#: Output topics of the smoother: name -> (type, offered QoS), as the forward ones.
SMOOTHED_TOPICS: dict[str, tuple[str, str]] = {
    "/odometry/smoothed": (MSGTYPE_ODOMETRY, "reliable"),
    "/gps/smoothed": (MSGTYPE_NAVSATFIX, "reliable"),
}
_TOL = STAMP_TOLERANCE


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
