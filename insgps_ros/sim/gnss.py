"""GNSS receiver simulation: position (and Doppler velocity) fixes of the antenna.

The position error of each fix is resolved in the local ENU frame at the true
antenna position (REP-103) and is the sum of

* white noise, ``sigma_h`` per horizontal axis (east and north each) and ``sigma_v`` up,
* a first-order Gauss-Markov error per axis (steady-state ``correlated_sigma_h`` /
  ``correlated_sigma_v``, correlation time ``correlation_time``), discretised
  exactly at the fix times and started from its stationary distribution.

The reported covariance is the total (white plus correlated), as receivers
report it. Fixes inside an outage, and randomly dropped NO_FIX epochs, are
invalid and carry NaN positions.

With ``velocity_sigma > 0`` each fix also carries the antenna's velocity over
ground in ENU (Doppler velocity, as marine receivers give it): the true
antenna velocity plus white noise of ``velocity_sigma`` per axis, valid on the
same epochs as the positions (none inside an outage or on a NO_FIX epoch). Its
noise comes from a separate generator, so the position errors of a seed are
the same with and without velocities.

All random draws are made for every epoch
whatever its validity, so a run with an outage has the same errors outside it
as the same seed without one.

Units: s, m, rad (geodetic latitude/longitude), ellipsoidal height m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.earth import C_e_n, ecef_to_geodetic
from insgps_ros.nav.imu_model import gauss_markov


@dataclass(frozen=True)
class GnssErrorModel:
    """Error figures of a simulated GNSS receiver (1-sigma, SI units).

    The defaults reproduce the paper's standalone GPS (about +-5 m, taken as
    2-sigma per horizontal axis), white only.

    Attributes
    ----------
    rate_hz : float
        Fix rate, Hz (see :func:`fix_times`).
    sigma_h : float
        White position noise per horizontal axis (east and north each), m.
    sigma_v : float
        White position noise, up, m.
    correlated_sigma_h, correlated_sigma_v : float
        Steady-state sigma of the first-order Gauss-Markov error per horizontal
        axis and up, m.
    correlation_time : float
        Gauss-Markov correlation time, s.
    outages : tuple of (start, end)
        Intervals in s from the start of the run; fixes strictly inside
        ``start < t - t_start < end`` are invalid.
    no_fix_probability : float
        Probability that an epoch outside the outages is a NO_FIX epoch.
    latency : float
        Receiver latency, s. Reserved: not applied by :func:`simulate_gnss`.
    jumps : tuple of (start, end, east, north, up)
        Multipath jumps: from ``start`` to ``end`` (s from the start of the run,
        ``start <= t - t_start < end``) the fixes are offset by ``(east, north,
        up)`` m on top of the other errors, and the receiver does not know it
        (the reported covariance stays as it is).
    velocity_sigma : float
        White noise of the Doppler velocity per ENU axis, m/s; 0 (the default):
        the receiver gives no velocity.
    """

    rate_hz: float = 1.0
    sigma_h: float = 2.5
    sigma_v: float = 5.0
    correlated_sigma_h: float = 0.0
    correlated_sigma_v: float = 0.0
    correlation_time: float = 60.0
    outages: tuple[tuple[float, float], ...] = ()
    no_fix_probability: float = 0.0
    latency: float = 0.0
    jumps: tuple[tuple[float, float, float, float, float], ...] = ()
    velocity_sigma: float = 0.0

    def validate(self) -> GnssErrorModel:
        """Check the figures; return ``self`` or raise ValueError naming the field."""
        for name in (
            "sigma_h",
            "sigma_v",
            "correlated_sigma_h",
            "correlated_sigma_v",
            "latency",
            "velocity_sigma",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"GnssErrorModel.{name} must be finite and >= 0, got {v!r}")
        for name in ("rate_hz", "correlation_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"GnssErrorModel.{name} must be finite and > 0, got {v!r}")
        if not 0.0 <= self.no_fix_probability <= 1.0:
            p = self.no_fix_probability
            raise ValueError(f"GnssErrorModel.no_fix_probability must be in [0, 1], got {p!r}")
        for o in self.outages:
            if len(o) != 2 or not (math.isfinite(o[0]) and math.isfinite(o[1]) and o[0] <= o[1]):
                raise ValueError(f"GnssErrorModel.outages: need (start, end), start <= end; got {o!r}")
        for j in self.jumps:
            if len(j) != 5 or not (all(math.isfinite(x) for x in j) and j[0] <= j[1]):
                raise ValueError(f"GnssErrorModel.jumps: need (start, end, east, north, up); got {j!r}")
        return self

    def cov_enu(self) -> NDArray:
        """Receiver-reported ENU position covariance (total), m^2, shape (3, 3)."""
        h = self.sigma_h**2 + self.correlated_sigma_h**2
        return np.diag([h, h, self.sigma_v**2 + self.correlated_sigma_v**2])

    def velocity_cov_enu(self) -> NDArray:
        """Receiver-reported ENU velocity covariance, (m/s)^2, shape (3, 3)."""
        return self.velocity_sigma**2 * np.eye(3)


@dataclass(frozen=True, eq=False)
class GnssFixes:
    """Simulated GNSS fixes (antenna position).

    Attributes
    ----------
    t : ndarray, shape (N,)
        Fix (measurement) times, s.
    lat, lon : ndarray, shape (N,)
        Geodetic latitude and longitude, rad; NaN where not ``valid``.
    alt : ndarray, shape (N,)
        Ellipsoidal height, m; NaN where not ``valid``.
    cov_enu : ndarray, shape (N, 3, 3)
        Reported ENU position covariance, m^2 (same for every epoch; meaningless
        where not ``valid``).
    valid : ndarray of bool, shape (N,)
        False inside outages and on NO_FIX epochs.
    error_enu : ndarray, shape (N, 3)
        True error added (measured minus true antenna position, ENU at the true
        position), m; NaN where not ``valid``.
    v_enu : ndarray, shape (N, 3) or None
        Measured antenna velocity over ground, ENU at the true position, m/s;
        NaN where not ``valid``. None when the model has ``velocity_sigma == 0``.
    v_cov_enu : ndarray, shape (N, 3, 3) or None
        Its reported covariance, (m/s)^2.
    v_error_enu : ndarray, shape (N, 3) or None
        True velocity error added (measured minus true), m/s; NaN where not ``valid``.
    """

    t: NDArray
    lat: NDArray
    lon: NDArray
    alt: NDArray
    cov_enu: NDArray
    valid: NDArray
    error_enu: NDArray
    v_enu: NDArray | None = None
    v_cov_enu: NDArray | None = None
    v_error_enu: NDArray | None = None


def fix_times(t0: float, t1: float, rate_hz: float) -> NDArray:
    """Fix times ``t0, t0 + 1/rate_hz, ...`` up to and including ``t1``, s.

    Computed as ``t0 + k / rate_hz`` (no accumulated rounding); ``t1`` is
    included when it lies on the grid to within 1e-9 of a period.
    """
    if not (rate_hz > 0.0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    if t1 < t0:
        return np.empty(0)
    n = math.floor((t1 - t0) * rate_hz + 1e-9) + 1
    return t0 + np.arange(n) / rate_hz


def simulate_gnss(
    t_fix: ArrayLike,
    r_ant_e: ArrayLike,
    model: GnssErrorModel,
    rng: np.random.Generator,
    *,
    t_start: float = 0.0,
    v_ant_e: ArrayLike | None = None,
    rng_velocity: np.random.Generator | None = None,
) -> GnssFixes:
    """Simulate receiver fixes from the true antenna positions.

    Parameters
    ----------
    t_fix : array_like, shape (N,)
        Fix times, s, strictly increasing.
    r_ant_e : array_like, shape (N, 3)
        True antenna ECEF positions at ``t_fix``, m (IMU position plus the
        lever arm, computed by the caller).
    model : GnssErrorModel
        Error figures.
    rng : numpy.random.Generator
        Source of the errors.
    t_start : float, optional
        Start of the run, s: ``model.outages`` are relative to it.
    v_ant_e : array_like, shape (N, 3), optional
        True antenna ECEF velocity (relative to the Earth, resolved in ECEF) at
        ``t_fix``, m/s (Groves eq. 14.105 without errors: computed by the caller).
        Needed when ``model.velocity_sigma > 0``.
    rng_velocity : numpy.random.Generator, optional
        Source of the velocity noise (its own stream, so that ``rng``'s draws do
        not depend on whether there are velocities). Needed when
        ``model.velocity_sigma > 0``.

    Returns
    -------
    GnssFixes
    """
    model.validate()
    t = np.asarray(t_fix, dtype=float)
    r = np.asarray(r_ant_e, dtype=float)
    n = t.shape[0]
    if t.ndim != 1 or r.shape != (n, 3):
        raise ValueError(f"expected t_fix (N,) and r_ant_e (N, 3); got {t.shape}, {r.shape}")
    if n > 1 and not np.all(np.diff(t) > 0.0):
        raise ValueError("fix times must be strictly increasing")

    # Draw everything for every epoch (fixed order), whatever its validity.
    z_white = rng.standard_normal((n, 3))
    z_corr = rng.standard_normal((n, 3))
    u_nofix = rng.random(n)

    sig_w = np.array([model.sigma_h, model.sigma_h, model.sigma_v])
    sig_c = np.array([model.correlated_sigma_h, model.correlated_sigma_h, model.correlated_sigma_v])
    err = sig_w * z_white
    if n:
        err = err + gauss_markov(t, sig_c, model.correlation_time, z_corr, x0=sig_c * z_corr[0])

    valid = u_nofix >= model.no_fix_probability
    rel = t - t_start
    for start, end, de, dn, du in model.jumps:
        err = err + np.where(((rel >= start) & (rel < end))[:, None], np.array([de, dn, du]), 0.0)
    for start, end in model.outages:
        valid &= ~((rel > start) & (rel < end))

    lat0, lon0, _ = ecef_to_geodetic(r)
    # ENU -> ECEF at the true position: v_e = C_e_n^T v_n.
    r_meas = r + np.einsum("nji,nj->ni", C_e_n(lat0, lon0), err)
    lat, lon, alt = ecef_to_geodetic(r_meas)
    for a in (lat, lon, alt):
        a[~valid] = np.nan
    err = err.copy()
    err[~valid] = np.nan
    cov = np.broadcast_to(model.cov_enu(), (n, 3, 3)).copy()
    fixes = GnssFixes(t=t.copy(), lat=lat, lon=lon, alt=alt, cov_enu=cov, valid=valid, error_enu=err)
    if model.velocity_sigma <= 0.0:
        return fixes
    if v_ant_e is None or rng_velocity is None:
        raise ValueError("velocity_sigma > 0 needs v_ant_e and rng_velocity")
    v = np.asarray(v_ant_e, dtype=float)
    if v.shape != (n, 3):
        raise ValueError(f"expected v_ant_e (N, 3) = {(n, 3)}; got {v.shape}")
    # ECEF -> ENU at the true antenna position: v_n = C_e_n v_e.
    v_true_enu = np.einsum("nij,nj->ni", C_e_n(lat0, lon0), v)
    v_err = model.velocity_sigma * rng_velocity.standard_normal((n, 3))
    v_err[~valid] = np.nan
    return replace(
        fixes,
        v_enu=v_true_enu + v_err,
        v_cov_enu=np.broadcast_to(model.velocity_cov_enu(), (n, 3, 3)).copy(),
        v_error_enu=v_err,
    )
