"""Motion constraints as measurements: zero updates and the non-holonomic constraint (Groves 2nd ed. ch. 15).

What a platform cannot do is information too, and it costs no sensor:

* a wheeled vehicle does not slide sideways or leave the ground, and a vessel
  sways and heaves only a little: the lateral and vertical velocity of a point
  of the body are near zero (non-holonomic constraint, Groves section 15.4.1;
  :func:`nonholonomic_measurement`);
* a platform at rest has zero velocity (zero-velocity update, ZUPT, Groves
  section 15.3.1; :func:`zero_velocity_measurement`) and does not turn relative
  to the Earth (zero angular-rate update, ZARU, section 15.3.2;
  :func:`zero_rate_measurement`). :class:`StationaryDetector` tells rest from
  the IMU alone, so that the updates hold through a GNSS outage.

Each function gives ``z`` (the INS's prediction minus the constraint's value)
and ``H`` for the 15 INS error states of :mod:`insgps_ros.nav.error_model`
(estimate minus truth, ``C_hat_b_e = exp([psi x]) C_b_e``), ready for
:meth:`insgps_ros.nav.ekf.ErrorStateEKF.update`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.earth import OMEGA_IE_E
from insgps_ros.nav.error_model import BG, DV, N_INS_STATES, PSI
from insgps_ros.nav.rotation import skew
from insgps_ros.nav.strapdown import NavState

_I3 = np.eye(3)


def nonholonomic_measurement(nav: NavState, w_ib_b: NDArray, lever_arm_b: NDArray) -> tuple[NDArray, NDArray]:
    """Lateral and vertical body velocity of a point ``l_b`` as a measurement of zero (Groves section 15.4.1).

    The point's velocity relative to the Earth, in the body frame, is
    ``v_b = C_hat_e_b v_hat_e + w_eb_b x l_b`` with ``w_eb_b = w_ib_b - C_e_b w_ie_e``.
    With ``C_hat_e_b = C_e_b (I - [psi x])`` and ``w_hat_ib_b = w_ib_b - db_g``
    its error is ``dv_b = C_e_b dv_e + C_e_b [v_e x] psi + [l_b x] db_g``;
    rows 2 and 3 (left, up) are the constraint.

    Parameters
    ----------
    nav : NavState
        INS solution.
    w_ib_b : ndarray, shape (3,)
        Bias-corrected angular rate, body frame, rad/s.
    lever_arm_b : ndarray, shape (3,)
        IMU origin to the constrained point (a ground vehicle's rear axle, a
        vessel's pivot point), body FLU, m.

    Returns
    -------
    z : ndarray, shape (2,)
        The point's lateral and vertical body velocity, m/s.
    H : ndarray, shape (2, 15)
    """
    C_e_b = nav.C_b_e.T
    w_eb_b = np.asarray(w_ib_b, float) - C_e_b @ OMEGA_IE_E
    v_b = C_e_b @ nav.v_e + np.cross(w_eb_b, lever_arm_b)
    H = np.zeros((3, N_INS_STATES))
    H[:, DV] = C_e_b
    H[:, PSI] = C_e_b @ skew(nav.v_e)
    H[:, BG] = skew(lever_arm_b)
    return v_b[1:], H[1:]


def zero_velocity_measurement(nav: NavState) -> tuple[NDArray, NDArray]:
    """The velocity relative to the Earth as a measurement of zero (ZUPT; Groves section 15.3.1).

    Returns
    -------
    z : ndarray, shape (3,)
        ``v_hat_e``, m/s.
    H : ndarray, shape (3, 15)
    """
    H = np.zeros((3, N_INS_STATES))
    H[:, DV] = _I3
    return nav.v_e.copy(), H


def zero_rate_measurement(nav: NavState, w_ib_b: NDArray) -> tuple[NDArray, NDArray]:
    """The angular rate relative to the Earth as a measurement of zero (ZARU; Groves section 15.3.2).

    At rest the gyros measure the Earth's rate only: ``z = w_hat_ib_b - C_e_b w_ie_e``,
    whose error is ``-db_g`` (the attitude error's part, ``[C_e_b w_ie_e x] psi``, is
    below 1e-4 of it and left out).

    Parameters
    ----------
    nav : NavState
    w_ib_b : ndarray, shape (3,)
        Bias-corrected angular rate, rad/s (a mean over the rest window).

    Returns
    -------
    z : ndarray, shape (3,)
        rad/s.
    H : ndarray, shape (3, 15)
    """
    H = np.zeros((3, N_INS_STATES))
    H[:, BG] = -_I3
    return np.asarray(w_ib_b, float) - nav.C_b_e.T @ OMEGA_IE_E, H


@dataclass
class StationaryDetector:
    """Rest from the IMU alone: over the last ``window`` s the specific force and the rate hold still.

    At rest the accelerometers measure gravity only and the gyros the Earth's
    rate only: the standard deviation of ``|f_ib_b|`` over the window stays
    below ``accel_std`` (m/s^2) and the largest ``|w_ib_b|`` below ``rate``
    (rad/s). A vessel at a quay moves with the water and a parked car with its
    engine: the thresholds say how still is still (the tests hold the defaults
    against waves).

    Parameters
    ----------
    window : float
        s.
    accel_std : float
        m/s^2.
    rate : float
        rad/s.
    """

    window: float = 1.0
    accel_std: float = 0.05
    rate: float = 0.02
    _t: deque[float] = field(default_factory=deque, repr=False)
    _f: deque[float] = field(default_factory=deque, repr=False)
    _w: deque[NDArray] = field(default_factory=deque, repr=False)

    def add(self, t: float, f_ib_b: NDArray, w_ib_b: NDArray) -> None:
        """One IMU sample (body frame; raw or compensated, as long as it is always the same)."""
        self._t.append(t)
        self._f.append(math.sqrt(float(f_ib_b @ f_ib_b)))
        self._w.append(np.asarray(w_ib_b, float))
        while self._t and self._t[0] < t - self.window:
            self._t.popleft()
            self._f.popleft()
            self._w.popleft()

    @property
    def stationary(self) -> bool:
        """True when a full window of samples is still."""
        if len(self._t) < 3 or self._t[-1] - self._t[0] < 0.9 * self.window:
            return False
        f = np.fromiter(self._f, float, len(self._f))
        w = np.array(self._w)
        return bool(f.std() < self.accel_std and np.sqrt((w * w).sum(axis=1)).max() < self.rate)

    def mean_rate(self) -> NDArray:
        """Mean angular rate over the window, rad/s (the ZARU's measurement)."""
        return np.mean(np.array(self._w), axis=0)

    def clear(self) -> None:
        self._t.clear()
        self._f.clear()
        self._w.clear()
