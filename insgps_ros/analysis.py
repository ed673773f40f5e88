"""Run a simulated scenario through INS alone, GNSS alone and INS+GNSS; error statistics.

Errors are position errors of the point each solution estimates: the IMU
origin for INS and INS+GNSS, the antenna for GNSS alone. They are resolved in
the local ENU frame at the start point (the ``map`` frame), in m.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from insgps_ros.nav.chi2 import chi2_threshold
from insgps_ros.nav.earth import C_e_n, ecef_to_enu, ecef_to_geodetic, geodetic_to_ecef
from insgps_ros.nav.error_model import DR, GnssErrorProcess
from insgps_ros.nav.loosely_coupled import FilterConfig, LooselyCoupled
from insgps_ros.nav.strapdown import integrate
from insgps_ros.sim.scenario import Scenario, SimulatedRun

HORIZONTAL_SOLUTIONS = ("ins", "gnss", "fused")


@dataclass
class Solution:
    """A position solution sampled at times ``t``.

    Attributes
    ----------
    name : str
        ``ins``, ``gnss`` or ``fused``.
    t : ndarray, shape (N,)
        Times, s.
    p_enu : ndarray, shape (N, 3)
        Estimated position in the local ENU frame at the datum, m.
    error_enu : ndarray, shape (N, 3)
        Estimate minus truth, ENU, m.
    cov_enu : ndarray, shape (N, 3, 3) or None
        Position covariance the solution claims, ENU, m^2.
    """

    name: str
    t: NDArray
    p_enu: NDArray
    error_enu: NDArray
    cov_enu: NDArray | None = None


def filter_config(scenario: Scenario) -> FilterConfig:
    """The filter configuration that matches a scenario's sensors (as a user would set it)."""
    g = scenario.gnss
    process = None
    if g.correlated_sigma_h > 0.0 or g.correlated_sigma_v > 0.0:
        process = GnssErrorProcess(
            (g.correlated_sigma_h, g.correlated_sigma_h, g.correlated_sigma_v), g.correlation_time
        )
    ie = scenario.initial_error
    return FilterConfig(
        noise=scenario.imu.noise,
        lever_arm_b=scenario.lever_arm_b,
        gnss_process=process,
        init_position_sigma=ie.position,
        init_velocity_sigma=ie.velocity,
        init_heading_sigma=ie.heading,
    )


def _datum_rotation(run: SimulatedRun) -> NDArray:
    lat, lon, _ = ecef_to_geodetic(run.truth.r_e[0])
    return C_e_n(lat, lon)


def run_fused(
    run: SimulatedRun,
    config: FilterConfig | None = None,
    progress: Callable[[float], None] | None = None,
) -> Solution:
    """Closed-loop INS+GNSS over a simulated run, output at the IMU rate.

    Parameters
    ----------
    run : SimulatedRun
    config : FilterConfig, optional
        Defaults to :func:`filter_config` of the run's scenario.
    progress : callable, optional
        Called with the fraction done, now and then.
    """
    config = config or filter_config(run.scenario)
    lc = LooselyCoupled(config, run.initial)
    g = run.gnss
    fix_index = {round(t * run.scenario.profile.rate): i for i, t in enumerate(g.t) if g.valid[i]}
    n = len(run.t_imu)
    r_e = np.empty((n, 3))
    P_e = np.empty((n, 3, 3))
    f, w = run.imu.f_ib_b, run.imu.w_ib_b
    for k in range(n):
        nav = lc.add_imu(run.t_imu[k], f[k], w[k])
        i = fix_index.get(k + 1)
        if i is not None:
            lc.add_gnss_position(g.t[i], g.lat[i], g.lon[i], g.alt[i], g.cov_enu[i])
            nav = lc.nav
        r_e[k] = nav.r_e
        P_e[k] = lc.ekf.P[DR, DR]
        if progress is not None and k % 10000 == 0:
            progress(k / n)
    C = _datum_rotation(run)
    p_enu = ecef_to_enu(r_e, run.truth.r_e[0])
    err = p_enu - ecef_to_enu(run.truth.r_e[1:], run.truth.r_e[0])
    return Solution("fused", run.t_imu.copy(), p_enu, err, C @ P_e @ C.T)


def run_free_ins(run: SimulatedRun) -> Solution:
    """INS alone from the same (perturbed) initial solution, no corrections, no bias estimates."""
    r_e, _, _ = integrate(run.initial, run.t_imu, run.imu.f_ib_b, run.imu.w_ib_b)
    p_enu = ecef_to_enu(r_e, run.truth.r_e[0])
    err = p_enu - ecef_to_enu(run.truth.r_e[1:], run.truth.r_e[0])
    return Solution("ins", run.t_imu.copy(), p_enu, err)


def gnss_solution(run: SimulatedRun) -> Solution:
    """GNSS alone: the valid antenna fixes, compared with the true antenna position."""
    g = run.gnss
    v = g.valid
    r_e = geodetic_to_ecef(g.lat[v], g.lon[v], g.alt[v])
    p_enu = ecef_to_enu(r_e, run.truth.r_e[0])
    err = p_enu - ecef_to_enu(run.r_ant_e[v], run.truth.r_e[0])
    return Solution("gnss", g.t[v].copy(), p_enu, err, g.cov_enu[v].copy())


def horizontal_nees(sol: Solution) -> NDArray:
    """Horizontal normalised estimation error squared ``e^T P^-1 e`` (2 DOF) at each sample."""
    if sol.cov_enu is None:
        raise ValueError(f"solution {sol.name!r} has no covariance")
    e = sol.error_enu[:, :2]
    return np.einsum("ni,ni->n", e, np.linalg.solve(sol.cov_enu[:, :2, :2], e[..., None])[..., 0])


def error_stats(sol: Solution, outages: tuple[tuple[float, float], ...] = (), after: float = 30.0) -> dict:
    """Horizontal error statistics of a solution, m.

    Parameters
    ----------
    sol : Solution
    outages : tuple of (start, end)
        GNSS outages, s; the maximum error inside each is reported.
    after : float
        Statistics over ``t >= after`` only (the filter's convergence), s.

    Returns
    -------
    dict
        ``rms_h``, ``max_h``, ``outage_max_h`` (list, one per outage), ``n``;
        for the fused solution also ``nees_h_mean``, ``inside_2sigma`` (fraction
        of epochs with horizontal NEES below 4: inside the Mahalanobis 2-sigma
        ellipse, 86.5 % for a consistent filter) and ``inside_95`` (NEES below
        5.99: inside the 95 % ellipse).
    """
    h = np.hypot(sol.error_enu[:, 0], sol.error_enu[:, 1])
    sel = sol.t >= after
    out = {
        "n": int(sel.sum()),
        "rms_h": float(np.sqrt(np.mean(h[sel] ** 2))),
        "max_h": float(np.max(h[sel])),
        "outage_max_h": [float(np.max(h[(sol.t >= a) & (sol.t <= b)], initial=0.0)) for a, b in outages],
    }
    if sol.cov_enu is not None and sol.name == "fused":
        nees = horizontal_nees(sol)[sel]
        out["nees_h_mean"] = float(np.mean(nees))
        out["inside_2sigma"] = float(np.mean(nees < 4.0))
        out["inside_95"] = float(np.mean(nees < chi2_threshold(0.95, 2)))
    return out


def _nees_of_seed(args: tuple[str, int]) -> NDArray:
    """Horizontal NEES time series of one Monte Carlo run (top level, so it pickles)."""
    from insgps_ros.sim.scenario import load_scenario, simulate

    name, seed = args
    return horizontal_nees(run_fused(simulate(load_scenario(name), seed)))


def monte_carlo_nees(
    scenario: str, seeds: range | list[int], workers: int | None = None, after: float = 30.0
) -> dict:
    """Filter consistency over many seeds, runs spread over processes.

    Parameters
    ----------
    scenario : str
        Scenario name.
    seeds : sequence of int
        One simulated run per seed (sensor errors and initial error differ; truth is shared).
    workers : int, optional
        Processes; default ``os.cpu_count()``.
    after : float
        Epochs before this time (s) are left out of the statistics.

    Returns
    -------
    dict
        ``nees_h_mean`` (over seeds and epochs), ``inside_2sigma`` (fraction of
        epochs with NEES < 4, the Mahalanobis 2-sigma ellipse), ``inside_95``
        (NEES < 5.99, the 95 % ellipse), ``t`` and ``nees_h_mean_t`` (mean over
        seeds at each epoch), ``runs``.
    """
    import os
    from concurrent.futures import ProcessPoolExecutor

    from insgps_ros.sim.scenario import load_scenario
    from insgps_ros.sim.trajectory import make_trajectory

    seeds = list(seeds)
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        nees = np.array(list(pool.map(_nees_of_seed, [(scenario, s) for s in seeds])))
    t = make_trajectory(load_scenario(scenario).profile).t[1:]
    sel = t >= after
    return {
        "runs": len(seeds),
        "nees_h_mean": float(nees[:, sel].mean()),
        "inside_2sigma": float(np.mean(nees[:, sel] < 4.0)),
        "inside_95": float(np.mean(nees[:, sel] < chi2_threshold(0.95, 2))),
        "t": t,
        "nees_h_mean_t": nees.mean(axis=0),
    }
