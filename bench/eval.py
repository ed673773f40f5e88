"""Accuracy evaluation (issue 11): Monte Carlo of harbour_patrol with a 60 s GNSS outage in a turn.

``make eval`` (or ``python bench/eval.py``) simulates ``harbour_patrol`` for the
tactical, industrial and consumer IMU presets over 20 seeds (``--seeds N`` for
fewer), with an extra GNSS outage from 635 to 695 s around the 180 deg turn at
650-680 s, runs the fusion exactly as ``insgps replay`` does (``FusionComponent``
with its own alignment, the simulated run's matching parameters, the INS
in-process), then the smoother, and prints a markdown table: the horizontal
error at the end of the outage (mean, median, p90), the horizontal RMS over the
run (t >= 30 s) forward and smoothed, and the mean horizontal NEES forward and
smoothed.

Filter variants (``--configs``): ``15`` (``filter.scale_factors: false``),
``21`` (``filter.scale_factors: true``), ``default`` (the preset's choice; on a
checkout without the option the only one there is, so the same script measures
``main``: ``PYTHONPATH=/path/to/main python bench/eval.py --configs default``).

``--budget`` adds the error budget at the end of the outage: from the truth, the
INS is integrated through the outage from the true state with one error source
at a time (the filter's position, velocity, tilt and heading errors at the start
of the outage; its accelerometer and gyro bias errors over the outage; the
sensors' scale factors, misalignments and cross-axis terms, g-sensitivity and
noise, as far as the filter does not compensate them), and the horizontal error
each gives at the end of the outage is reported (mean norm over seeds; they add
up as vectors to the total to first order).

``--gnss-velocity-sigma 0.1`` gives the simulated receiver Doppler velocities
(white, m/s per ENU axis, on the valid fix epochs) and feeds them to the fusion
(``FusionComponent.on_velocity``) after the fix of the same epoch; the other
draws of a seed stay as they are, so the runs pair with those without.

The statistics are computed from the components' own outputs (no bags), at
10 Hz for the forward filter and the smoother.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import fields, replace
from typing import Any

import numpy as np

from insgps_ros.graph import params as params_mod
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.gps_sim import GpsSimComponent
from insgps_ros.graph.imu_sim import ImuSimComponent
from insgps_ros.nav.earth import C_e_n, ecef_to_enu, ecef_to_geodetic
from insgps_ros.nav.error_model import DR
from insgps_ros.nav.rotation import dcm_to_rotvec, rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState, mechanise
from insgps_ros.sim.scenario import SimulatedRun, load_scenario, matching_parameters, simulate
from insgps_ros.sim.trajectory import ideal_imu

SCENARIO = "harbour_patrol"
OUTAGE = (635.0, 695.0)  # s: around the 180 deg turn at 650-680 s
#: Outage added to the scenario (harbour_patrol's own are 15 and 30 s); None: the scenario's first.
EXTRA_OUTAGE: tuple[float, float] | None = OUTAGE
#: ``--scenario``: name -> (extra outage or None, default duration or None for the whole run).
#: ``sea_trial_60n`` is the held-out run (issue 11): nothing is tuned on it.
SCENARIOS: dict[str, tuple[tuple[float, float] | None, float | None]] = {
    "harbour_patrol": ((635.0, 695.0), 760.0),
    "sea_trial_60n": (None, None),
    "coastal_transit": (None, None),
}
GRADES = ("tactical", "industrial", "consumer")
#: Sensors of the evaluation that are not presets: name -> (the filter's imu.grade, ImuErrorModel fields
#: of the simulated sensor, their SI values). ``consumer_issue11`` is the consumer IMU of issue 11's
#: table (100 deg/h, 5 mg, 1000 ppm, 1 mrad): the filter is told its datasheet figures (imu.*).
SENSORS: dict[str, tuple[str, dict[str, float]]] = {
    "consumer_issue11": (
        "consumer",
        {
            "gyroscope_bias_sigma": 100.0 * math.pi / 180.0 / 3600.0,
            "accelerometer_bias_sigma": 5e-3 * 9.80665,
            "accelerometer_scale_factor_sigma": 1000e-6,
            "gyroscope_scale_factor_sigma": 1000e-6,
            "accelerometer_misalignment_sigma": 1e-3,
            "gyroscope_misalignment_sigma": 1e-3,
            "accelerometer_cross_axis_sigma": 1000e-6,
        },
    ),
}
AFTER = 30.0  # statistics over t >= AFTER, s
DURATION = 760.0  # s simulated by default (the 20-minute scenario's first 760 s: outage at 635-695 s)
DECIMATE = 10  # every 10th IMU sample (10 Hz)
#: Simulate the grade's Gauss-Markov bias instability (``--no-instability``: the sensors of main's simulator).
INSTABILITY = os.environ.get("INSGPS_EVAL_INSTABILITY", "1") != "0"
CONFIGS: dict[str, dict[str, Any]] = {
    "default": {},
    "15": {"filter.scale_factors": False},
    "21": {"filter.scale_factors": True},
    "27": {"filter.scale_factors": True, "filter.gyro_misalignment": True},
    # A vessel's motion constraint (README, Motion constraints): its velocity through the water is
    # along its keel (sway and heave loose), the water current estimated while GNSS is fused.
    "vessel": {
        "constraints.nonholonomic": True,
        "constraints.lateral_sigma": 0.3,
        "constraints.vertical_sigma": 0.6,
        "constraints.current_time": 120.0,
        "constraints.rate": 0.5,
    },
}
# Experiment variants: INSGPS_EVAL_CONFIGS='{"name": {...params...}}' adds configs.
CONFIGS.update(json.loads(os.environ.get("INSGPS_EVAL_CONFIGS", "{}")))
#: ``--sim-without``: error sources taken out of the simulation, to see what limits the filter (the
#: filter is left as it is). Sensor terms: the ImuErrorModel sigmas zeroed in the simulated IMU (the
#: other draws of a seed stay as they are). ``gyro_instability`` / ``accel_instability``: the
#: Gauss-Markov bias instability out of the simulation *and* the filter (told there is none).
ABLATIONS: dict[str, tuple[str, ...]] = {
    "gyro_misalignment": ("gyroscope_misalignment_sigma",),
    "accel_misalignment": ("accelerometer_misalignment_sigma", "accelerometer_cross_axis_sigma"),
    "g_sensitivity": ("gyroscope_g_sensitivity_sigma",),
    "scale_factors": ("accelerometer_scale_factor_sigma", "gyroscope_scale_factor_sigma"),
    "gyro_instability": (),
    "accel_instability": (),
}
#: The ablation of this process (:func:`ablate`): terms of :data:`ABLATIONS` and the factor on the
#: simulated white GNSS error (``--gnss-white-scale``), and the simulated GNSS velocity noise, m/s per
#: ENU axis (``--gnss-velocity-sigma``; 0: no velocities).
WITHOUT: tuple[str, ...] = ()
GNSS_WHITE_SCALE = 1.0
GNSS_VELOCITY_SIGMA = 0.0
BUDGET_TERMS = (
    "position",
    "velocity",
    "tilt",
    "heading",
    "accel_const",
    "gyro_const",
    "accel_bias_drift",
    "gyro_bias_drift",
    "accel_scale",
    "accel_misalign",
    "gyro_scale",
    "gyro_misalign",
    "g_sensitivity",
    "noise",
)
#: Window before the outage over which the motion is averaged for the "at the start" terms, s.
BUDGET_REFERENCE = 15.0
#: Fixes this long before and after the outage go into :func:`gnss_draw_chi2`, s.
GNSS_DRAW_WINDOW = 35.0


def configure(name: str) -> None:
    """Evaluate scenario ``name`` (:data:`SCENARIOS`): sets SCENARIO, OUTAGE and EXTRA_OUTAGE."""
    global SCENARIO, OUTAGE, EXTRA_OUTAGE
    extra, _ = SCENARIOS[name]
    SCENARIO, EXTRA_OUTAGE = name, extra
    OUTAGE = extra if extra is not None else tuple(load_scenario(name).gnss.outages[0])


def ablate(
    without: tuple[str, ...] = (), gnss_white_scale: float = 1.0, gnss_velocity_sigma: float = 0.0
) -> str:
    """Take the error sources ``without`` (:data:`ABLATIONS`) out of this process's runs; a label suffix.

    The instability terms patch the grade presets (:meth:`ImuErrorStates.preset`, which the simulator
    and the filter both read) for the rest of the process: call it in a worker, once.
    """
    global WITHOUT, GNSS_WHITE_SCALE, GNSS_VELOCITY_SIGMA
    from insgps_ros.nav import imu_model

    unknown = set(without) - set(ABLATIONS)
    if unknown:
        raise ValueError(f"unknown --sim-without term(s): {sorted(unknown)}")
    WITHOUT, GNSS_WHITE_SCALE = tuple(without), float(gnss_white_scale)
    GNSS_VELOCITY_SIGMA = float(gnss_velocity_sigma)
    terms = {
        "gyroscope_bias_instability": "gyro_instability",
        "accelerometer_bias_instability": "accel_instability",
    }
    off = {k: 0.0 for k, term in terms.items() if term in WITHOUT}
    if off:
        for g, es in imu_model._ERROR_STATES.items():
            imu_model._ERROR_STATES[g] = replace(es, **off)
    suffix = "".join(f" -{t}" for t in WITHOUT)
    suffix += f" gnss x{GNSS_WHITE_SCALE:g}" if GNSS_WHITE_SCALE != 1.0 else ""
    return suffix + (f" vel {GNSS_VELOCITY_SIGMA:g} m/s" if GNSS_VELOCITY_SIGMA > 0.0 else "")


def scenario(grade: str, outage: tuple[float, float] | None = None, duration: float | None = None) -> Any:
    """:data:`SCENARIO` with the ``grade`` IMU (and, for ``harbour_patrol``, the extra outage)."""

    outage = EXTRA_OUTAGE if outage is None else outage
    sc = load_scenario(SCENARIO)
    model = sensor_model(grade, ablated=True)
    if INSTABILITY and "bias_instability" in {f.name for f in fields(model)}:
        model = replace(model, bias_instability=True)
    sc = replace(sc, imu=model)
    if outage is not None:
        sc = replace(sc, gnss=replace(sc.gnss, outages=(*sc.gnss.outages, tuple(outage))))
    if duration is not None:
        sc = replace(sc, profile=replace(sc.profile, duration=float(duration)))
    if GNSS_WHITE_SCALE != 1.0:
        g = sc.gnss
        k = GNSS_WHITE_SCALE
        sc = replace(sc, gnss=replace(g, sigma_h=g.sigma_h * k, sigma_v=g.sigma_v * k))
    if GNSS_VELOCITY_SIGMA > 0.0:
        sc = replace(sc, gnss=replace(sc.gnss, velocity_sigma=GNSS_VELOCITY_SIGMA))
    return sc


def sensor_model(grade: str, ablated: bool = False) -> Any:
    """The simulated IMU of ``grade`` (a preset or one of :data:`SENSORS`; ``ablated``: less WITHOUT)."""
    from insgps_ros.nav.imu_model import ImuErrorModel

    if grade not in SENSORS:
        model = ImuErrorModel.preset(grade)
    else:
        preset, figures = SENSORS[grade]
        model = ImuErrorModel.preset(preset)
        noise = {k: v for k, v in figures.items() if k in {f.name for f in fields(model.noise)}}
        rest = {k: v for k, v in figures.items() if k not in noise}
        model = replace(model, noise=replace(model.noise, **noise), **rest)
    if ablated:
        model = replace(model, **{f: 0.0 for t in WITHOUT for f in ABLATIONS[t]})
    return model


def fusion_values(run: SimulatedRun, grade: str, overrides: dict[str, Any]) -> dict:
    """The parameters ``insgps simulate`` writes for the run, in-process INS, plus ``overrides``."""
    p = matching_parameters(run)
    p["imu.grade"] = SENSORS[grade][0] if grade in SENSORS else grade
    if grade in SENSORS:  # the datasheet figures of the sensor (ppm, mrad as the parameters take them)
        m = sensor_model(grade)
        p["imu.gyroscope_bias_sigma"] = m.noise.gyroscope_bias_sigma
        p["imu.accelerometer_bias_sigma"] = m.noise.accelerometer_bias_sigma
        p["imu.gyroscope_scale_sigma"] = m.gyroscope_scale_factor_sigma * 1e6
        p["imu.accelerometer_scale_sigma"] = m.accelerometer_scale_factor_sigma * 1e6
        p["imu.gyroscope_misalignment_sigma"] = m.gyroscope_misalignment_sigma * 1e3
    p["ins.mode"] = "internal"
    known = {q.name for q in params_mod.PARAMETERS}
    if overrides.get("filter.scale_factors"):
        # 21 states on every grade: the simulated sensor's scale-factor sigmas as the prior.

        m = sensor_model(grade)
        overrides = {
            **overrides,
            "imu.gyroscope_scale_sigma": m.gyroscope_scale_factor_sigma * 1e6,
            "imu.accelerometer_scale_sigma": m.accelerometer_scale_factor_sigma * 1e6,
            "imu.gyroscope_misalignment_sigma": m.gyroscope_misalignment_sigma * 1e3,
        }
    p.update({k: v for k, v in overrides.items() if k in known})
    return params_mod.parse(p)


def _enu(run: SimulatedRun, r_e: np.ndarray) -> np.ndarray:
    return ecef_to_enu(r_e, run.truth.r_e[0])


def run_one(
    grade: str,
    seed: int,
    config: str,
    smooth: bool = True,
    budget: bool = False,
    duration: float | None = None,
) -> dict[str, Any]:
    """One simulated run through the fusion (and the smoother): its statistics."""
    sc = scenario(grade, duration=duration)
    run = simulate(sc, seed)
    values = fusion_values(run, grade, CONFIGS[config])
    fc = FusionComponent(values)
    store = None
    workdir = tempfile.mkdtemp(prefix="insgps_eval_")
    if smooth:
        from insgps_ros.smoother import EpochStore

        store = EpochStore(workdir, segment=lambda: (fc.loops, fc.counters.reinitialisations))
        fc.recorder = store
    imu, gps = ImuSimComponent(run), GpsSimComponent(run)
    C = C_e_n(*ecef_to_geodetic(run.truth.r_e[0])[:2])
    n = len(run.t_imu)
    idx, r_f, P_f = [], [], []
    t0, t1 = OUTAGE
    start_state = end_state = None
    samples = []
    t_wall = time.perf_counter()
    for k in range(n):
        t = float(run.t_imu[k])
        for sample, _ in imu.until(t):
            fc.on_imu(sample)
            samples.append(sample)
        if abs(t - t1) < 1e-6 and fc.nav is not None:
            end_state = fc.nav
        if k % DECIMATE == DECIMATE - 1 and fc.nav is not None and fc.ekf is not None:
            idx.append(k)
            r_f.append(fc.nav.r_e)
            P_f.append(fc.ekf.P[DR, DR].copy())
        for fix in gps.until(t):
            fc.on_fix(fix)
        for vel in gps.velocities_until(t):  # after the fix of the same epoch
            fc.on_velocity(vel)
        if abs(t - t0) < 1e-6 and fc.nav is not None:
            start_state = (fc.nav, fc.b_a.copy(), fc.b_g.copy(), _scale_estimates(fc))
    forward_time = time.perf_counter() - t_wall
    idx_a = np.array(idx)
    truth_enu = _enu(run, run.truth.r_e[idx_a + 1])
    err_f = _enu(run, np.array(r_f)) - truth_enu
    cov_f = C @ np.array(P_f) @ C.T
    t_f = run.t_imu[idx_a]
    states = fc.ekf.n if fc.ekf else 0
    out: dict[str, Any] = {"grade": grade, "seed": seed, "config": config, "states": states}
    out.update(_stats("fwd", t_f, err_f, cov_f))
    k_end = round(t1 * sc.profile.rate) - 1
    e_end = _enu(run, end_state.r_e[None])[0] - _enu(run, run.truth.r_e[k_end + 1][None])[0]
    out["end_outage_h"] = float(np.hypot(e_end[0], e_end[1]))
    sel = (t_f > t0) & (t_f <= t1)
    out["outage_max_h"] = float(np.max(np.hypot(err_f[sel, 0], err_f[sel, 1])))
    out["forward_time"] = forward_time
    out["gnss_draw_chi2"] = gnss_draw_chi2(run, t0, t1)
    if gps.has_velocity:
        out["velocities_accepted"] = fc.counters.velocities_accepted
        out["velocities_rejected"] = fc.counters.velocities_rejected
    if store is not None:
        out.update(_smoothed(run, fc, store, samples, C))
        store.close()
    if budget and start_state is not None:
        out["budget"] = error_budget(run, start_state, t0, t1)
        out["budget_filter_end"] = [float(e_end[0]), float(e_end[1])]
    return out


def gnss_draw_chi2(run: SimulatedRun, t0: float, t1: float, window: float = GNSS_DRAW_WINDOW) -> float:
    """How unusual the run's GNSS errors around the outage are: chi-square (2 dof) of their mean.

    The mean horizontal error (East, North; fix minus truth, m) of the valid fixes in the
    ``window`` s before ``t0`` and after ``t1``, normalised by its variance under the simulated
    error model (white ``sigma_h^2 / N`` plus the Gauss-Markov part, ``sigma_c^2`` times the mean
    of ``exp(-|t_i - t_j| / tau)`` over the pairs). Its mean over the seeds is 2 for the model;
    the smoothed position inside the outage leans on these fixes, so the smoother's NEES there
    follows it seed by seed.
    """
    g, model = run.gnss, run.scenario.gnss
    sel = g.valid & (((g.t >= t0 - window) & (g.t < t0)) | ((g.t > t1) & (g.t <= t1 + window)))
    t = g.t[sel]
    if len(t) == 0:
        return math.nan
    m = g.error_enu[sel, :2].mean(axis=0)
    corr = np.exp(-np.abs(t[:, None] - t[None, :]) / model.correlation_time).mean()
    var = model.sigma_h**2 / len(t) + model.correlated_sigma_h**2 * corr
    return float(m @ m / var)


def _scale_estimates(fc: FusionComponent) -> tuple[np.ndarray, ...]:
    """The filter's scale-factor estimates (accelerometer, gyro; fractions) and gyro misalignments
    (six, rad, at ``insgps_ros.nav.error_model.MISALIGNMENT``), zero without the states."""
    out = []
    for name, n in (("s_a", 3), ("s_g", 3), ("m_g", 6)):
        v = getattr(fc, name, None)
        out.append(np.zeros(n) if v is None else np.array(v))
    return tuple(out)


#: Horizontal Mahalanobis distance squared beyond which an output is misleading: outside the 5-sigma
#: ellipse of its own covariance (wrong and confident).
MISLEADING_D2 = 25.0


def _stats(prefix: str, t: np.ndarray, err: np.ndarray, cov: np.ndarray) -> dict[str, float]:
    d2_all = np.einsum("ni,ni->n", err[:, :2], np.linalg.solve(cov[:, :2, :2], err[:, :2, None])[..., 0])
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    sel = t >= AFTER
    e = err[sel, :2]
    nees = d2_all[sel]
    h = np.hypot(e[:, 0], e[:, 1])
    t0, t1 = OUTAGE
    inside = (t[sel] > t0) & (t[sel] <= t1)
    return {
        f"{prefix}_rms_h": float(np.sqrt(np.mean(h**2))),
        f"{prefix}_nees_h": float(np.mean(nees)),
        f"{prefix}_nees_outage": float(np.mean(nees[inside])),
        f"{prefix}_nees_fixes": float(np.mean(nees[~inside])),
        # From the first output on (not only after AFTER): the seconds a user is misled.
        f"{prefix}_misleading_s": float(np.count_nonzero(d2_all > MISLEADING_D2) * dt),
    }


def _smoothed(run: SimulatedRun, fc: FusionComponent, store: Any, samples: list, C: np.ndarray) -> dict:
    from insgps_ros.smoother import rts_backward, smoothed_states

    records = store.records()
    sm = rts_backward(records, store.allocate_smoothed())
    k_of = {round(float(t) * run.scenario.profile.rate): i for i, t in enumerate(run.t_imu)}
    t_s, r_s, P_s = [], [], []
    for st in smoothed_states(records, sm, fc.config, samples):
        k = k_of.get(round(st.t * run.scenario.profile.rate))
        if k is None or k % DECIMATE != DECIMATE - 1:
            continue
        t_s.append(k)
        r_s.append(st.nav.r_e)
        P_s.append(st.P[DR, DR])
    k_a = np.array(t_s)
    err = _enu(run, np.array(r_s)) - _enu(run, run.truth.r_e[k_a + 1])
    cov = C @ np.array(P_s) @ C.T
    t = run.t_imu[k_a]
    out = _stats("smo", t, err, cov)
    t0, t1 = OUTAGE
    sel = (t > t0) & (t <= t1)
    out["smo_outage_max_h"] = float(np.max(np.hypot(err[sel, 0], err[sel, 1])))
    return out


# ------------------------------------------------------------------------------------------ budget
def error_budget(run: SimulatedRun, start: tuple, t0: float, t1: float) -> dict[str, list[float]]:
    """Horizontal error (ENU E, N; m) at ``t1`` that each error source alone gives over ``[t0, t1]``.

    The INS is integrated from the true state at ``t0`` with the true (error-free)
    IMU output plus one error term; ``total`` has every term at once (the
    filter's own error at ``t1`` to the linearisation). The sensor errors left
    after the filter's compensation ``f = (f_meas - b_hat) / (1 + s_hat)`` are
    split into what they were before the outage, held constant (``*_const``: the
    bias error plus scale factor, misalignment and g-sensitivity acting on the
    mean motion of the last :data:`BUDGET_REFERENCE` s; the filter sees these as
    a bias), and what changes with the motion inside the outage (``*_scale``,
    ``*_misalign``, ``g_sensitivity``: the same matrices times the change of
    specific force and rate since then, the turn) or with time
    (``*_bias_drift``), plus the white noise. ``tilt`` and ``heading`` are the
    filter's attitude error at ``t0``, ``position`` and ``velocity`` its other errors.

    Parameters
    ----------
    run : SimulatedRun
    start : tuple
        The filter at ``t0``: ``(nav, b_a, b_g, (s_a, s_g[, m_g]))`` (corrected
        solution, bias estimates, m/s^2 and rad/s, scale-factor estimates,
        fractions, and gyro misalignment estimates, rad; zero if not estimated).
    t0, t1 : float
        Outage start and end, s.

    Returns
    -------
    dict
        Term name to ``[east, north]`` error at ``t1``, m.
    """
    nav, b_a_hat, b_g_hat, scale = start
    s_a_hat, s_g_hat = scale[0], scale[1]
    m_g_hat = scale[2] if len(scale) > 2 else np.zeros(6)
    rate = run.scenario.profile.rate
    k0 = round(t0 * rate)  # truth index of t0 (truth.t[k0] == t0)
    k1 = round(t1 * rate)
    kr = k0 - round(BUDGET_REFERENCE * rate)
    truth = run.truth
    _, f_all, w_all = ideal_imu(truth)
    im = run.imu
    f_true, w_true = f_all[k0:k1], w_all[k0:k1]  # samples k0 .. k1-1 end at truth.t[k0+1 .. k1]
    f_ref, w_ref = f_all[kr:k0].mean(axis=0), w_all[kr:k0].mean(axis=0)
    t = run.t_imu[k0:k1]
    M_a, M_g, S_g = im.M_a, im.M_g, im.S_g
    Da = np.diag(np.diag(M_a) - s_a_hat)  # scale-factor error left after the estimate
    Dg = np.diag(np.diag(M_g) - s_g_hat)
    Oa, Og = M_a - np.diag(np.diag(M_a)), M_g - np.diag(np.diag(M_g))
    Og[(np.array([0, 0, 1, 1, 2, 2]), np.array([1, 2, 0, 2, 0, 1]))] -= m_g_hat  # left after the estimate
    f_meas, w_meas = im.f_ib_b[k0:k1], im.w_ib_b[k0:k1]
    n_a = f_meas - f_true @ (np.eye(3) + M_a).T - im.b_a[k0:k1]
    n_g = w_meas - w_true @ (np.eye(3) + M_g).T - f_true @ S_g.T - im.b_g[k0:k1]
    df_f, dw_w, dw_f = f_true - f_ref, w_true - w_ref, f_true - f_ref
    shape = f_true.shape
    df = {
        "accel_const": np.broadcast_to(im.b_a[k0] - b_a_hat + (Da + Oa) @ f_ref, shape),
        "accel_bias_drift": im.b_a[k0:k1] - im.b_a[k0],
        "accel_scale": df_f @ Da.T,
        "accel_misalign": df_f @ Oa.T,
        "noise": n_a,
    }
    dw = {
        "gyro_const": np.broadcast_to(im.b_g[k0] - b_g_hat + (Dg + Og) @ w_ref + S_g @ f_ref, shape),
        "gyro_bias_drift": im.b_g[k0:k1] - im.b_g[k0],
        "gyro_scale": dw_w @ Dg.T,
        "gyro_misalign": dw_w @ Og.T,
        "g_sensitivity": dw_f @ S_g.T,
        "noise": n_g,
    }
    tr0 = truth.state(k0)
    lat, lon, _ = ecef_to_geodetic(tr0.r_e)
    Cn = C_e_n(lat, lon)  # ECEF -> ENU
    psi_n = Cn @ dcm_to_rotvec(nav.C_b_e @ tr0.C_b_e.T)  # attitude error, ENU
    init = {
        "position": ("r", nav.r_e - tr0.r_e),
        "velocity": ("v", nav.v_e - tr0.v_e),
        "tilt": ("psi", Cn.T @ np.array([psi_n[0], psi_n[1], 0.0])),
        "heading": ("psi", Cn.T @ np.array([0.0, 0.0, psi_n[2]])),
    }
    r_true_end = truth.r_e[k1]

    def integrate(state: NavState, f: np.ndarray, w: np.ndarray) -> list[float]:
        s = state
        for j in range(len(t)):
            s = mechanise(s, f[j], w[j], float(t[j]))
        e = Cn @ (s.r_e - r_true_end)
        return [float(e[0]), float(e[1])]

    def start_with(terms: tuple[str, ...]) -> NavState:
        r, v, C = tr0.r_e.copy(), tr0.v_e.copy(), tr0.C_b_e.copy()
        for name in terms:
            kind, d = init[name]
            if kind == "r":
                r = r + d
            elif kind == "v":
                v = v + d
            else:
                C = rotvec_to_dcm(d) @ C
        return NavState(tr0.t, r, v, C)

    out: dict[str, list[float]] = {}
    zero = np.zeros(shape)
    for name in BUDGET_TERMS:
        state = start_with((name,) if name in init else ())
        out[name] = integrate(state, f_true + df.get(name, zero), w_true + dw.get(name, zero))
    out["total"] = integrate(start_with(tuple(init)), f_true + sum(df.values()), w_true + sum(dw.values()))
    # Terms the filter cannot separate (levelling ties tilt to the accelerometer bias), taken together.
    out["tilt+accel_const"] = integrate(start_with(("tilt",)), f_true + df["accel_const"], w_true)
    out["gyro_all"] = integrate(
        start_with(()), f_true, w_true + sum(v for k, v in dw.items() if k != "noise")
    )
    return out


# ------------------------------------------------------------------------------------------ report
def _job(args: tuple) -> dict[str, Any]:
    try:
        os.nice(5)
    except OSError:
        pass
    *job, (without, gnss_white_scale, *vel), name = args
    configure(name)
    suffix = ablate(without, gnss_white_scale, *vel)
    row = run_one(*job)
    row["scenario"] = name
    if suffix:
        row["config"] += suffix
        row["sim_without"], row["gnss_white_scale"] = list(without), gnss_white_scale
        row["gnss_velocity_sigma"] = float(vel[0]) if vel else 0.0
    return row


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (grade, config): the statistics of the table."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["grade"], r["config"]), []).append(r)
    table = []
    for (grade, config), rs in groups.items():
        end = np.array([r["end_outage_h"] for r in rs])
        row = {
            "grade": grade,
            "config": config,
            "states": rs[0]["states"],
            "runs": len(rs),
            "end_mean": float(end.mean()),
            "end_median": float(np.median(end)),
            "end_p90": float(np.percentile(end, 90)),
        }
        keys = ("fwd_rms_h", "smo_rms_h", "fwd_nees_h", "smo_nees_h", "smo_outage_max_h")
        keys += ("fwd_misleading_s", "smo_misleading_s")
        keys += ("fwd_nees_outage", "smo_nees_outage", "fwd_nees_fixes", "smo_nees_fixes", "gnss_draw_chi2")
        for key in keys:
            vals = [r[key] for r in rs if key in r]
            row[key] = float(np.mean(vals)) if vals else math.nan
            # Standard error of the mean over the runs: inside the outage each run is about one
            # correlated draw, so its NEES mean over 20 seeds is uncertain by several tenths.
            se = float(np.std(vals, ddof=1) / math.sqrt(len(vals))) if len(vals) > 1 else math.nan
            row[key + "_se"] = se
        if all("budget" in r for r in rs):
            row["budget"] = {
                k: float(np.mean([np.hypot(*r["budget"][k]) for r in rs])) for k in rs[0]["budget"]
            }
        table.append(row)
    order = {g: i for i, g in enumerate(GRADES)}
    table.sort(key=lambda r: (order.get(r["grade"], 9), r["config"]))
    return table


def markdown(table: list[dict[str, Any]], label: str = "") -> str:
    """The table in markdown."""
    lines = [
        "| IMU | filter | states | runs | end of outage: mean / median / p90 (m) "
        "| smoothed max in outage (m) "
        "| RMS fwd / smo (m) | NEES_h fwd / smo | NEES_h in the outage fwd / smo (+- s.e.) "
        "| GNSS draws around the outage, chi2 (2 for the model) | misleading s fwd / smo (total) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def nees(r: dict[str, Any], key: str) -> str:
        se = r.get(key + "_se", math.nan)
        return f"{r[key]:.2f}" + ("" if math.isnan(se) else f" +- {se:.2f}")

    for r in table:
        lines.append(
            f"| {r['grade']} | {label or r['config']} | {r['states']} | {r['runs']} "
            f"| {r['end_mean']:.2f} / {r['end_median']:.2f} / {r['end_p90']:.2f} "
            f"| {r['smo_outage_max_h']:.2f} | {r['fwd_rms_h']:.2f} / {r['smo_rms_h']:.2f} "
            f"| {r['fwd_nees_h']:.2f} / {r['smo_nees_h']:.2f} "
            f"| {nees(r, 'fwd_nees_outage')} / {nees(r, 'smo_nees_outage')} | {nees(r, 'gnss_draw_chi2')} "
            f"| {r['fwd_misleading_s'] * r['runs']:.1f} / {r['smo_misleading_s'] * r['runs']:.1f} |"
        )
    return "\n".join(lines)


def side_by_side(table: list[dict[str, Any]], sigma: float) -> str:
    """Position fixes only beside fixes with Doppler velocities of ``sigma`` m/s, per IMU and filter."""
    suffix = f" vel {sigma:g} m/s"
    by = {(r["grade"], r["config"]): r for r in table}
    lines = [
        f"| IMU | filter | end of outage, mean (m): positions / + velocity {sigma:g} m/s | RMS fwd (m) "
        "| NEES_h fwd | misleading s fwd (total) |",
        "|---|---|---|---|---|---|",
    ]
    for (grade, config), p in by.items():
        v = by.get((grade, config + suffix))
        if config.endswith(suffix) or v is None:
            continue
        lines.append(
            f"| {grade} | {config} | {p['end_mean']:.2f} / {v['end_mean']:.2f} "
            f"| {p['fwd_rms_h']:.2f} / {v['fwd_rms_h']:.2f} | {p['fwd_nees_h']:.2f} / {v['fwd_nees_h']:.2f} "
            f"| {p['fwd_misleading_s'] * p['runs']:.1f} / {v['fwd_misleading_s'] * v['runs']:.1f} |"
        )
    return "\n".join(lines)


def budget_markdown(table: list[dict[str, Any]]) -> str:
    """The error budget (mean horizontal norm per source, m) in markdown."""
    rows = [r for r in table if "budget" in r]
    if not rows:
        return ""
    terms = [*BUDGET_TERMS, "tilt+accel_const", "gyro_all", "total"]
    head = "| IMU | filter | " + " | ".join(terms) + " | filter's own |"
    lines = [head, "|" + "---|" * (len(terms) + 3)]
    for r in rows:
        b = r["budget"]
        lines.append(
            f"| {r['grade']} | {r['config']} | "
            + " | ".join(f"{b[k]:.2f}" for k in terms)
            + f" | {r['end_mean']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    ap.add_argument("--first-seed", type=int, default=0, help="start at this seed (resume a run)")
    ap.add_argument("--grades", nargs="+", default=list(GRADES), choices=[*GRADES, *SENSORS])
    ap.add_argument("--configs", nargs="+", default=["15", "21"], choices=list(CONFIGS))
    ap.add_argument("--budget", action="store_true", help="also the error budget at the end of the outage")
    ap.add_argument("--no-smooth", action="store_true")
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help=f"s simulated (default: harbour_patrol {DURATION:.0f}, the outage and a minute after; "
        "sea_trial_60n the whole run)",
    )
    ap.add_argument(
        "--scenario",
        default="harbour_patrol",
        choices=list(SCENARIOS),
        help="harbour_patrol (default; extra outage 635-695 s) or the held-out sea_trial_60n",
    )
    ap.add_argument("-j", "--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--json", default=None, help="write the rows and the table here")
    ap.add_argument("--rows", default=None, help="append each run's row to this JSON-lines file as it ends")
    ap.add_argument("--from-rows", default=None, help="only summarise the rows of this JSON-lines file")
    ap.add_argument("--label", default="", help="name of the filter column (e.g. main)")
    ap.add_argument(
        "--sim-without",
        nargs="+",
        default=[],
        choices=list(ABLATIONS),
        help="take these error sources out of the simulation (the instabilities out of the filter too): "
        "what limits the filter",
    )
    ap.add_argument(
        "--gnss-white-scale", type=float, default=1.0, help="factor on the simulated white GNSS error"
    )
    ap.add_argument(
        "--gnss-velocity-sigma",
        type=float,
        default=0.0,
        help="simulated GNSS Doppler velocity noise, m/s per ENU axis, fed to the fusion (0: none)",
    )
    ap.add_argument(
        "--with-velocity",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="run every job twice, position fixes only and with Doppler velocities of SIGMA m/s, "
        "and print the two side by side",
    )
    a = ap.parse_args(argv)
    if a.from_rows:
        with open(a.from_rows) as fh:
            rows = [json.loads(line) for line in fh if line.strip()]
        table = summarise(rows)
        print(markdown(table, a.label))
        if any("budget" in r for r in rows):
            print()
            print(budget_markdown(table))
        return 0
    # Seed-major order: an interrupted run (Ctrl-C) still has every grade and filter on its first seeds.
    configure(a.scenario)
    duration = a.duration if a.duration is not None else SCENARIOS[a.scenario][1]
    velocities = [a.gnss_velocity_sigma] + ([a.with_velocity] if a.with_velocity > 0.0 else [])
    jobs = [
        (
            g,
            s,
            c,
            not a.no_smooth,
            a.budget,
            duration,
            (tuple(a.sim_without), a.gnss_white_scale, vel),
            a.scenario,
        )
        for s in range(a.first_seed, a.seeds)
        for g in a.grades
        for c in a.configs
        for vel in velocities
    ]
    t = time.perf_counter()
    rows: list[dict[str, Any]] = []
    log = open(a.rows, "a") if a.rows else None
    try:
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            futures = [pool.submit(_job, j) for j in jobs]
            for fut in as_completed(futures):
                row = fut.result()
                rows.append(row)
                if log is not None:
                    log.write(json.dumps(row) + "\n")
                    log.flush()
    except KeyboardInterrupt:
        print(f"interrupted: {len(rows)} of {len(jobs)} runs", file=sys.stderr)
    finally:
        if log is not None:
            log.close()
    table = summarise(rows)
    print(
        f"{SCENARIO}, outage {OUTAGE[0]:.0f}-{OUTAGE[1]:.0f} s, seeds {a.first_seed}-{a.seeds - 1}, "
        f"{time.perf_counter() - t:.0f} s"
    )
    print(markdown(table, a.label))
    if a.with_velocity > 0.0:
        print()
        print(side_by_side(table, a.with_velocity))
    if a.budget:
        print()
        print("Error budget: horizontal error at the end of the outage from each source alone (mean norm, m)")
        print(budget_markdown(table))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"rows": rows, "table": table}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
