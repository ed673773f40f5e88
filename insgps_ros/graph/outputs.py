"""What the fusion component hands its host: IMU-rate states, their runs, and the other messages.

Plain data, no ROS: :class:`FusionOutput` lists per topic what one call of a
:class:`~insgps_ros.graph.fusion.FusionComponent` method publishes;
:class:`FusedState` (one IMU-rate output) and :class:`FusedRun` (many, as arrays)
are encoded only when a host asks; :class:`InsRun` is the hosted INS's
``/ins/odom`` the same way. :class:`EpochRecord` is what the forward filter
knew at an epoch, for the smoother; :class:`FusionCounters` the counts on
``/diagnostics``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import repeat

from numpy.typing import NDArray

from insgps_ros.graph.frames import MapFrame, nav_to_fix
from insgps_ros.graph.types import DiagStatus, GnssFix, ImuSample, Odom, Transform
from insgps_ros.nav.error_model import DR
from insgps_ros.nav.strapdown import NavState


@dataclass(slots=True)
class FusedState:
    """One IMU-rate output of the fusion (``/odometry/filtered`` and ``/gps/filtered``), unencoded.

    The messages are made only when a host asks (:meth:`odom`, :meth:`fix`), so
    a host that encodes many at once (:mod:`insgps_ros.graph.blocks`) or drops
    some (``output.rate``) pays nothing per sample for them.

    Attributes
    ----------
    nav : NavState
        Corrected INS state.
    w_ib_b : ndarray, shape (3,)
        Bias-corrected angular rate, rad/s.
    P : ndarray, shape (9, 9)
        Covariance of ``[dr_e, dv_e, psi_e]`` (m, m/s, rad), a copy.
    gyro_sigma : float
        Gyro white-noise sigma per sample, rad/s.
    map : MapFrame
        The map frame in force.
    service : int
        ``NavSatStatus.SERVICE_*`` bits of the fixes fused.
    base_frame, map_frame : str
        Frame ids.
    """

    nav: NavState
    w_ib_b: NDArray
    P: NDArray
    gyro_sigma: float
    map: MapFrame
    service: int
    base_frame: str
    map_frame: str

    @property
    def t(self) -> float:
        """Stamp, s."""
        return self.nav.t

    def odom(self) -> Odom:
        """``/odometry/filtered``: pose in ``map``, twist in the body frame, full covariance."""
        return self.map.odom(self.nav, self.w_ib_b, self.P, self.gyro_sigma, self.base_frame, self.map_frame)

    def fix(self) -> GnssFix:
        """``/gps/filtered``: the fused IMU-origin position with its ENU covariance."""
        return nav_to_fix(self.nav, self.P[DR, DR], self.base_frame, self.service)


@dataclass(slots=True)
class InsRun:
    """Consecutive states of the hosted INS as arrays (``/ins/odom``; :class:`FusedRun` adds covariances).

    Attributes
    ----------
    t : list of float
        Stamps, s.
    r_e, v_e : ndarray, shape (N, 3)
        ECEF position (m) and velocity (m/s).
    C_b_e : ndarray, shape (N, 3, 3)
        Attitude, body to ECEF.
    w_ib_b : ndarray, shape (N, 3)
        Bias-corrected angular rates, rad/s.
    """

    t: list[float]
    r_e: NDArray
    v_e: NDArray
    C_b_e: NDArray
    w_ib_b: NDArray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(slots=True)
class FusedRun(InsRun):
    """Consecutive IMU-rate outputs of the fusion as arrays: :class:`FusedState` of many samples.

    Made by the block path for a host that asks for them (``FusionComponent(runs=True)``,
    the offline host: :mod:`insgps_ros.graph.blocks` encodes them without a
    state object per sample); the same outputs as :meth:`states`.

    Attributes
    ----------
    t, r_e, v_e, C_b_e, w_ib_b
        As in :class:`InsRun`: the corrected INS states of the run and their rates.
    P : list of ndarray, shape (9, 9)
        The covariances of ``[dr_e, dv_e, psi_e]`` (m, m/s, rad) over the run.
    index : ndarray of int, shape (N,)
        The element of ``P`` of each output.
    gyro_sigma, map, service, base_frame, map_frame
        As in :class:`FusedState`, common to the run.
    """

    P: list[NDArray]
    index: NDArray
    gyro_sigma: float
    map: MapFrame
    service: int
    base_frame: str
    map_frame: str

    def states(self) -> list[FusedState]:
        """The outputs as :class:`FusedState` objects."""
        navs = map(NavState, self.t, self.r_e, self.v_e, self.C_b_e)
        P = [self.P[k] for k in self.index.tolist()]
        same = (self.gyro_sigma, self.map, self.service, self.base_frame, self.map_frame)
        return list(map(FusedState, navs, self.w_ib_b, P, *(repeat(x, len(self.t)) for x in same)))


_OUTPUT_LISTS = ("fused", "reset", "bias", "scale", "diagnostics", "log", "gps_odom", "datum", "tf", "ins")


@dataclass(slots=True)
class FusionOutput:
    """Messages to publish, as plain data, per topic."""

    #: /odometry/filtered and /gps/filtered (:class:`FusedRun` items only for a host that asks for them).
    fused: list[FusedState | FusedRun] = field(default_factory=list)
    reset: list[Odom] = field(default_factory=list)  # /ins/reset
    bias: list[ImuSample] = field(default_factory=list)  # /ins/imu_bias
    #: /ins/imu_scale: scale-factor estimates (only with the scale-factor states), one per correction.
    scale: list[ImuSample] = field(default_factory=list)
    diagnostics: list[tuple[float, list[DiagStatus]]] = field(default_factory=list)  # /diagnostics
    log: list[tuple[int, str]] = field(default_factory=list)  # (level, line) for the host's logger
    gps_odom: list[Odom] = field(default_factory=list)  # /odometry/gps
    datum: list[GnssFix] = field(default_factory=list)  # /datum (latched)
    tf: list[Transform] = field(default_factory=list)  # /tf (publish_tf)
    #: States of the hosted INS (``share_ins``: the host publishes them as ``/ins/odom``) and its rates
    #: (:class:`InsRun` items as :attr:`fused` has :class:`FusedRun` ones).
    ins: list[tuple[NavState, NDArray] | InsRun] = field(default_factory=list)

    def fused_states(self) -> list[FusedState]:
        """:attr:`fused` with every :class:`FusedRun` as its states."""
        return [x for f in self.fused for x in (f.states() if isinstance(f, FusedRun) else (f,))]

    @property
    def odom(self) -> list[Odom]:
        """``/odometry/filtered`` messages (made from :attr:`fused` on each access)."""
        return [f.odom() for f in self.fused_states()]

    @property
    def fix(self) -> list[GnssFix]:
        """``/gps/filtered`` messages (made from :attr:`fused` on each access)."""
        return [f.fix() for f in self.fused_states()]

    def extend(self, other: FusionOutput) -> None:
        """Append another output's messages."""
        for name in _OUTPUT_LISTS:
            items = getattr(other, name)
            if items:
                getattr(self, name).extend(items)


@dataclass(frozen=True)
class EpochRecord:
    """What the forward filter knew at one epoch, for a backward (smoothing) pass.

    Recorded at alignment (``x_plus = 0``, ``P_plus = P0``, ``Phi = I``) and at every
    accepted GNSS update, before the feedback.

    Attributes
    ----------
    t : float
        Epoch (an IMU sample time), s.
    nav : NavState
        INS solution at ``t`` before the feedback (the nominal the errors refer to).
    b_a, b_g : ndarray, shape (3,)
        Bias estimates the INS used up to ``t``, m/s^2 and rad/s.
    x_minus, P_minus : ndarray
        Predicted error state and covariance at ``t`` (before the update).
    x_plus, P_plus : ndarray
        After the update; ``x_plus[:15]`` is then fed back into ``nav`` and the biases.
    Phi : ndarray
        Error-state transition from the previous record's epoch (after its feedback) to ``t``.
    s_a, s_g : ndarray, shape (3,), or None
        Scale-factor estimates the INS used up to ``t`` (fractions); None without the states.
    m_g : ndarray, shape (6,), or None
        Gyro misalignment estimates (rad); None without the states.
    n_gm : int
        Gauss-Markov bias states (the last ones of ``x``; 0 or 6), fed back into ``b_a``, ``b_g``.
    """

    t: float
    nav: NavState
    b_a: NDArray
    b_g: NDArray
    x_minus: NDArray
    P_minus: NDArray
    x_plus: NDArray
    P_plus: NDArray
    Phi: NDArray
    s_a: NDArray | None = None
    s_g: NDArray | None = None
    m_g: NDArray | None = None
    n_gm: int = 0


@dataclass
class FusionCounters:
    """Counts reported on /diagnostics."""

    fixes_accepted: int = 0
    fixes_rejected: int = 0
    fixes_invalid: int = 0
    corrections_lost: int = 0
    fixes_too_old: int = 0
    velocities_accepted: int = 0
    velocities_rejected: int = 0
    reinitialisations: int = 0
    fixes_frozen: int = 0
    fixes_stale: int = 0
    fixes_jumped: int = 0
    #: GNSS velocities, set_pose requests and /ins/odom states refused for their values or stamps.
    velocities_invalid: int = 0
    set_pose_refused: int = 0
    ins_odom_invalid: int = 0
    #: Times the state or covariance was not finite: not published, the filter re-initialised.
    filter_resets: int = 0
    last_nis: float = math.nan
    #: Motion-constraint updates (``constraints.*``) by kind: nonholonomic, zero_velocity, zero_rate.
    constraints_accepted: dict[str, int] = field(default_factory=dict)
    constraints_rejected: dict[str, int] = field(default_factory=dict)
