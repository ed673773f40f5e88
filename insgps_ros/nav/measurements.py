"""GNSS measurement models of the loosely coupled filter: ``z`` and ``H`` (paper eq. 14-15; Groves ch. 14).

A GNSS position (:func:`position_measurement`, Groves eq. 14.104) or velocity
(:func:`velocity_measurement`, eq. 14.105) of the antenna gives the
measurement of the error state ``z = (INS at the antenna) - (GNSS)``, ECEF,
and its measurement matrix ``H``, with the lever arm from the IMU to the
antenna. The errors are those of :mod:`insgps_ros.nav.error_model` (estimate
minus truth); ``H`` has columns for the 15 INS states and the 3 GNSS error
states, which :meth:`insgps_ros.nav.ekf.ErrorStateEKF.update` lays out for the
filter's state.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.earth import OMEGA_IE_SKEW
from insgps_ros.nav.error_model import BG, DR, DV, EPS, N_INS_STATES, PSI
from insgps_ros.nav.rotation import skew
from insgps_ros.nav.strapdown import NavState

_I3 = np.eye(3)


def position_measurement(nav: NavState, lever_arm_b: NDArray, r_gnss_e: NDArray) -> tuple[NDArray, NDArray]:
    """Measurement ``z`` and matrix ``H`` for a GNSS position fix (paper eq. 14-15; Groves eq. 14.104).

    ``z = r_hat_ant - r_gnss`` with ``r_hat_ant = r_hat + C_hat l_b``, and
    ``z = dr - [(C l) x] psi - eps + w``.

    Parameters
    ----------
    nav : NavState
        INS solution at the fix time.
    lever_arm_b : ndarray, shape (3,)
        IMU origin to antenna, body frame, m.
    r_gnss_e : ndarray, shape (3,)
        Measured antenna ECEF position, m.

    Returns
    -------
    z : ndarray, shape (3,)
    H : ndarray, shape (3, 18)
        Columns for the 15 INS states and the 3 GNSS error states.
    """
    l_e = nav.C_b_e @ lever_arm_b
    z = nav.r_e + l_e - r_gnss_e
    H = np.zeros((3, N_INS_STATES + 3))
    H[:, DR] = _I3
    H[:, PSI] = -skew(l_e)
    H[:, EPS] = -_I3
    return z, H


def velocity_measurement(
    nav: NavState, w_ib_b: NDArray, lever_arm_b: NDArray, v_gnss_e: NDArray
) -> tuple[NDArray, NDArray]:
    """Measurement ``z`` and ``H`` for a GNSS velocity (Groves eq. 14.105 with the lever arm).

    ``v_hat_ant = v_hat + C_hat (w_ib_b x l_b) - Omega_ie C_hat l_b``.

    Parameters
    ----------
    nav : NavState
        INS solution at the measurement time.
    w_ib_b : ndarray, shape (3,)
        Bias-corrected angular rate, rad/s.
    lever_arm_b : ndarray, shape (3,)
        IMU origin to antenna, body frame, m.
    v_gnss_e : ndarray, shape (3,)
        Measured antenna ECEF velocity, m/s.

    Returns
    -------
    z : ndarray, shape (3,)
    H : ndarray, shape (3, 18)
    """
    rot_e = nav.C_b_e @ np.cross(w_ib_b, lever_arm_b)
    l_e = nav.C_b_e @ lever_arm_b
    z = nav.v_e + rot_e - OMEGA_IE_SKEW @ l_e - v_gnss_e
    H = np.zeros((3, N_INS_STATES + 3))
    H[:, DV] = _I3
    # d(C_hat x)/d psi = -[(C_hat x) x] for each lever-arm term (exact to first order in psi).
    H[:, PSI] = -skew(rot_e) + OMEGA_IE_SKEW @ skew(l_e)
    H[:, BG] = nav.C_b_e @ skew(lever_arm_b)
    return z, H
