"""WGS-84 Earth model: geodetic/ECEF conversion, local frames, gravity.

Frames follow REP-103/REP-105: ``e`` is ECEF (``earth``), ``n`` is the local
East-North-Up frame. Angles in rad, lengths in m, time in s. All functions are
vectorised over leading dimensions.

References
----------
Groves, P. D., *Principles of GNSS, Inertial, and Multisensor Integrated
Navigation Systems*, 2nd ed., Artech House, 2013 (chapter 2).
NIMA TR8350.2, *Department of Defense World Geodetic System 1984*, 3rd ed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.rotation import skew

#: Semi-major axis, m (WGS-84).
R_0 = 6378137.0
#: Flattening (WGS-84).
FLATTENING = 1.0 / 298.257223563
#: First eccentricity (Groves eq. 2.2).
E = np.sqrt(FLATTENING * (2.0 - FLATTENING))
#: Polar radius, m.
R_P = R_0 * (1.0 - FLATTENING)
#: Earth rotation rate, rad/s (Groves eq. 2.64).
OMEGA_IE = 7.292115e-5
#: Earth gravitational constant GM, m^3/s^2 (WGS-84).
MU = 3.986004418e14
#: Second gravitational constant J2 (WGS-84, Groves eq. 2.142).
J2 = 1.082627e-3
#: Earth-rate vector in ECEF, rad/s.
OMEGA_IE_E = np.array([0.0, 0.0, OMEGA_IE])
#: Earth-rate skew-symmetric matrix Omega_ie^e = [OMEGA_IE_E x], rad/s.
OMEGA_IE_SKEW = skew(OMEGA_IE_E)
_XY = np.array([1.0, 1.0, 0.0])
_I3 = np.eye(3)

# Somigliana normal-gravity constants (WGS-84, TR8350.2 eq. 4-1).
_GAMMA_EQUATOR = 9.7803253359
_GAMMA_POLE = 9.8321849378
_SOMIGLIANA_K = (R_P * _GAMMA_POLE) / (R_0 * _GAMMA_EQUATOR) - 1.0
_J2_TERM = 1.5 * J2 * R_0**2
_E2 = float(E**2)
_GEO_A = float(E**2 * R_0**2 / R_P)
_GEO_B = float(E**2 * R_0)


def radii_of_curvature(lat: ArrayLike) -> tuple[NDArray, NDArray]:
    """Meridian and transverse radii of curvature (Groves eq. 2.105, 2.106).

    Parameters
    ----------
    lat : array_like
        Geodetic latitude, rad.

    Returns
    -------
    R_N, R_E : ndarray
        North-south (meridian) and east-west (transverse) radii, m.
    """
    s2 = np.sin(lat) ** 2
    d = 1.0 - E**2 * s2
    return R_0 * (1.0 - E**2) / d**1.5, R_0 / np.sqrt(d)


def geodetic_to_ecef(lat: ArrayLike, lon: ArrayLike, h: ArrayLike) -> NDArray:
    """Curvilinear (geodetic) position to ECEF (Groves eq. 2.112).

    Parameters
    ----------
    lat, lon : array_like
        Geodetic latitude and longitude, rad.
    h : array_like
        Height above the WGS-84 ellipsoid, m.

    Returns
    -------
    r_e : ndarray, shape (..., 3)
        ECEF position, m.
    """
    lat, lon, h = np.broadcast_arrays(*map(np.asarray, (lat, lon, h)))
    _, R_E = radii_of_curvature(lat)
    cl = np.cos(lat)
    return np.stack(
        [
            (R_E + h) * cl * np.cos(lon),
            (R_E + h) * cl * np.sin(lon),
            ((1.0 - E**2) * R_E + h) * np.sin(lat),
        ],
        axis=-1,
    )


def ecef_to_geodetic(r_e: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """ECEF to geodetic position, closed form (Groves eq. 2.115-2.117, after Borkowski).

    Accurate to well below 1 mm for heights from -1e4 m to 1e7 m (two
    Newton refinements of the latitude are applied).

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    lat, lon, h : ndarray
        Geodetic latitude and longitude (rad), ellipsoidal height (m).
    """
    r_e = np.asarray(r_e, dtype=float)
    if r_e.shape == (3,):  # fast path for one position (per-message conversions)
        lat1, lon1, h1 = ecef_to_geodetic_xyz(*r_e.tolist())
        return np.float64(lat1), np.float64(lon1), np.float64(h1)  # type: ignore[return-value]
    x, y, z = r_e[..., 0], r_e[..., 1], r_e[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    # Bowring's initial parametric-latitude guess, then fixed-point refinement.
    beta = np.arctan2(z * R_0, p * R_P)
    lat = np.arctan2(z + (E**2 * R_0**2 / R_P) * np.sin(beta) ** 3, p - E**2 * R_0 * np.cos(beta) ** 3)
    for _ in range(2):
        beta = np.arctan2((1.0 - FLATTENING) * np.sin(lat), np.cos(lat))
        lat = np.arctan2(z + (E**2 * R_0**2 / R_P) * np.sin(beta) ** 3, p - E**2 * R_0 * np.cos(beta) ** 3)
    _, R_E = radii_of_curvature(lat)
    # Height from the stable projection onto the normal.
    h = p * np.cos(lat) + z * np.sin(lat) - R_0**2 / R_E
    return lat, lon, h


def ecef_to_geodetic_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`ecef_to_geodetic` of one position given as three floats, in scalar arithmetic."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    beta = math.atan2(z * R_0, p * R_P)
    lat = math.atan2(z + _GEO_A * math.sin(beta) ** 3, p - _GEO_B * math.cos(beta) ** 3)
    for _ in range(2):
        beta = math.atan2((1.0 - FLATTENING) * math.sin(lat), math.cos(lat))
        lat = math.atan2(z + _GEO_A * math.sin(beta) ** 3, p - _GEO_B * math.cos(beta) ** 3)
    sl = math.sin(lat)
    R_E = R_0 / math.sqrt(1.0 - _E2 * (sl * sl))
    return lat, lon, p * math.cos(lat) + z * sl - R_0**2 / R_E


def C_e_n_rows(lat: float, lon: float) -> tuple[tuple[float, float, float], ...]:
    """:func:`C_e_n` of one latitude and longitude (rad) as three row tuples of floats."""
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return (-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl)


def C_e_n(lat: ArrayLike, lon: ArrayLike) -> NDArray:
    """Rotation from ECEF to local ENU, so that ``v_n = C_e_n @ v_e``.

    Groves eq. 2.150 gives the NED form; ENU permutes its rows (REP-103).

    Parameters
    ----------
    lat, lon : array_like
        Geodetic latitude and longitude, rad.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    if isinstance(lat, (float, int)) and isinstance(lon, (float, int)):  # fast path for one position
        return np.array(C_e_n_rows(float(lat), float(lon)))
    lat, lon = np.broadcast_arrays(np.asarray(lat, float), np.asarray(lon, float))
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    return np.stack(
        [
            np.stack([-so, co, zero], axis=-1),
            np.stack([-sl * co, -sl * so, cl], axis=-1),
            np.stack([cl * co, cl * so, sl], axis=-1),
        ],
        axis=-2,
    )


def C_n_e(lat: ArrayLike, lon: ArrayLike) -> NDArray:
    """Rotation from local ENU to ECEF (transpose of :func:`C_e_n`)."""
    return np.swapaxes(C_e_n(lat, lon), -1, -2)


def gravitation_ecef(r_e: ArrayLike) -> NDArray:
    """Gravitational acceleration with the J2 term, in ECEF (Groves eq. 2.142).

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    gamma_e : ndarray, shape (..., 3)
        Gravitational acceleration (no centrifugal part), m/s^2.
    """
    r_e = np.asarray(r_e, dtype=float)
    if r_e.ndim == 1:  # fast path for the per-sample hot loop
        return np.array(gravitation_ecef_xyz(*r_e.tolist()))
    r2 = np.sum(r_e * r_e, axis=-1)
    k = 1.5 * J2 * R_0**2 / r2
    zr2 = r_e[..., 2] ** 2 / r2
    scale_xy = 1.0 + k * (1.0 - 5.0 * zr2)
    scale = np.stack([scale_xy, scale_xy, scale_xy + 2.0 * k], axis=-1)
    return (-MU / (r2 * np.sqrt(r2)))[..., None] * r_e * scale


def gravitation_ecef_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`gravitation_ecef` of one position given as three floats, in scalar arithmetic."""
    r2 = x * x + y * y + z * z
    k = _J2_TERM / r2
    zr2 = z * z / r2
    c = -MU / (r2 * math.sqrt(r2))
    s_xy = c * (1.0 + k * (1.0 - 5.0 * zr2))
    return s_xy * x, s_xy * y, c * (1.0 + k * (3.0 - 5.0 * zr2)) * z


def gravity_ecef_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`gravity_ecef` of one position given as three floats (the mechanisation's hot loop)."""
    gx, gy, gz = gravitation_ecef_xyz(x, y, z)
    w2 = OMEGA_IE * OMEGA_IE
    return gx + w2 * x, gy + w2 * y, gz


def gravity_ecef(r_e: ArrayLike) -> NDArray:
    """Gravity (gravitation plus centrifugal), ECEF, m/s^2 (Groves eq. 2.133)."""
    r_e = np.asarray(r_e, dtype=float)
    return gravitation_ecef(r_e) + OMEGA_IE**2 * r_e * _XY


def gravity_gradient_ecef(r_e: ArrayLike) -> NDArray:
    """Jacobian of gravity with respect to ECEF position, 1/s^2.

    The point-mass gradient ``-mu/r^3 (I - 3 u u^T)`` plus the centrifugal
    term ``-Omega_ie Omega_ie``; the J2 part (a 0.1 % correction) is omitted.
    Groves eq. 14.49 keeps only the radial part of the first term.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    r_e = np.asarray(r_e, dtype=float)
    if r_e.ndim > 1:  # (..., 3): many positions
        r = np.linalg.norm(r_e, axis=-1)[..., None]
        u = r_e / r
        G = (-MU / r**3)[..., None] * (_I3 - 3.0 * (u[..., :, None] * u[..., None, :]))
    else:
        r = np.linalg.norm(r_e)
        u = r_e / r
        G = -MU / r**3 * (_I3 - 3.0 * (u[:, None] * u))
    G[..., 0, 0] += OMEGA_IE**2
    G[..., 1, 1] += OMEGA_IE**2
    return G


def normal_gravity(lat: ArrayLike, h: ArrayLike = 0.0) -> NDArray:
    """Magnitude of normal gravity (Somigliana, with the free-air correction).

    Groves eq. 2.134 and 2.139. Used for checks and alignment, not in the
    mechanisation (which uses :func:`gravity_ecef`).

    Parameters
    ----------
    lat : array_like
        Geodetic latitude, rad.
    h : array_like
        Ellipsoidal height, m.

    Returns
    -------
    ndarray
        Gravity magnitude, m/s^2.
    """
    s2 = np.sin(lat) ** 2
    g0 = _GAMMA_EQUATOR * (1.0 + _SOMIGLIANA_K * s2) / np.sqrt(1.0 - E**2 * s2)
    m = OMEGA_IE**2 * R_0**2 * R_P / MU
    h = np.asarray(h, dtype=float)
    return g0 * (1.0 - 2.0 / R_0 * (1.0 + FLATTENING + m - 2.0 * FLATTENING * s2) * h + 3.0 / R_0**2 * h**2)


def ecef_to_enu(r_e: ArrayLike, datum_r_e: ArrayLike) -> NDArray:
    """ECEF positions to ENU coordinates relative to a datum, m.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF positions, m.
    datum_r_e : array_like, shape (3,)
        ECEF position of the local frame origin, m.
    """
    datum_r_e = np.asarray(datum_r_e, dtype=float)
    lat0, lon0, _ = ecef_to_geodetic(datum_r_e)
    return (np.asarray(r_e, dtype=float) - datum_r_e) @ C_e_n(lat0, lon0).T


def enu_to_ecef(p_n: ArrayLike, datum_r_e: ArrayLike) -> NDArray:
    """ENU coordinates relative to a datum to ECEF positions, m (inverse of :func:`ecef_to_enu`)."""
    datum_r_e = np.asarray(datum_r_e, dtype=float)
    lat0, lon0, _ = ecef_to_geodetic(datum_r_e)
    return datum_r_e + np.asarray(p_n, dtype=float) @ C_e_n(lat0, lon0)
