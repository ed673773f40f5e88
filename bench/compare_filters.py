"""Side by side on the same inputs: insgps_ros's filter, a textbook filter and KF-GINS (issue 23).

``python bench/compare_filters.py`` (not part of ``make test``) runs, on the same IMU samples
and GNSS fixes,

* ``ours``: ``FusionComponent`` as ``bench/eval.py`` runs it (its own alignment, the simulated
  run's matching parameters, in-process INS);
* ``ours-tight``: the same with the initial sigmas as tight as its parameters allow
  (``initial_heading`` is the true heading in both; ``init.heading_sigma`` 0.1 deg,
  ``init.velocity_sigma`` 0.05 m/s);
* ``tb-truth``: the textbook filter of ``test/textbook_lc.py`` (Groves ch. 5 and 14, written
  without reading insgps_ros's filter) started from the true state;
* ``tb-user``: the textbook filter started as a user would: position from the first fix, at rest,
  levelled tilt (correlated with the accelerometer bias), the heading of ``initial_heading``
  with ``init.heading_sigma`` (simulation), or the GNSS course (Husky);
* ``kfgins``: KF-GINS (i2Nav, a standard open C++ 21-state filter) started like ``tb-user``, when
  ``/tmp/kfgins/bin/KF-GINS`` and the converter ``/tmp/exp_kfgins/kfgins.py`` exist (neither is
  part of this repository).

Every filter is told the same sensor figures: those ``FusionComponent`` gets from its parameters
(``imu.grade`` and ``imu.*``: noise densities, bias random walks and turn-on sigmas, the
Gauss-Markov instability, scale-factor sigmas where it has scale-factor states).

Runs: ``--sim`` the simulated ``harbour_patrol`` (60 s outage at 635-695 s, as ``bench/eval.py``
adds it) and ``sea_trial_60n`` (its own 60 s outage at 690-750 s; simulated to 760 s) for the
tactical, industrial and consumer presets; ``--husky`` the real recording
``../shared/data/husky_gps_imu`` with the fixes withheld for 30 s from 100, 200 and 300 s after
the bag start, the withheld fixes as the reference, with the noise figures of
``config/husky.yaml`` and with figures estimated from the data at rest (238-246 s).

For every run it prints the horizontal error 10, 20, 30, 60 s into the outage and at its end, and
what each filter holds at the outage start with its 1-sigma: tilt (``psi`` North, East), heading,
velocity, accelerometer and gyro bias, against the truth (simulation) or against the textbook
filter's whole-data smoothed solution (Husky). ``--json`` writes every number.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))
sys.path.insert(0, str(ROOT / "bench"))

import eval as ev  # noqa: E402
import textbook_lc as tb  # noqa: E402

from insgps_ros.graph import params as params_mod  # noqa: E402
from insgps_ros.graph.fusion import FusionComponent  # noqa: E402
from insgps_ros.nav.error_model import BA, BG, DV, PSI  # noqa: E402

KFGINS_BIN = Path("/tmp/kfgins/bin/KF-GINS")
KFGINS_CONVERTER = Path("/tmp/exp_kfgins/kfgins.py")
#: ``../shared/data/husky_gps_imu`` from the checkout (or from its worktree's parent); ``--bag`` overrides.
HUSKY_BAG = next(
    (p for p in (d / "shared" / "data" / "husky_gps_imu" for d in ROOT.parents[:2]) if p.exists()),
    ROOT.parent / "shared" / "data" / "husky_gps_imu",
)
HUSKY_PARAMS = ROOT / "config" / "husky.yaml"
HUSKY_CUTS = (100.0, 200.0, 300.0)  # s after the bag start
HUSKY_CUT_LENGTH = 30.0
HUSKY_REST = (238.0, 246.0)  # s after the bag start: the robot stands still
CHECKPOINTS = (0.0, 10.0, 20.0, 30.0, 60.0)  # s into the outage (and its end)
SIM_RUNS = {"harbour_patrol": 760.0, "sea_trial_60n": 760.0}  # scenario -> simulated duration, s
G0 = 9.80665
MG = 1e-3 * G0
DEG_H = math.pi / 180.0 / 3600.0


# ------------------------------------------------------------------------------------- inputs
@dataclass
class Inputs:
    """One run's inputs, in the form every filter takes them.

    ``t``, ``f``, ``w``: the ``/imu/data`` samples (IMU frame FLU); ``fixes``: the fixes given to
    the filters (withheld ones removed); ``values``: ``FusionComponent``'s parameters;
    ``figures``, ``options``: what the textbook filter is told (the same figures); ``outage``: the
    time without fixes; ``t_hold``: the last fix before it, if not at its start.
    """

    name: str
    t: np.ndarray
    f: np.ndarray
    w: np.ndarray
    fixes: tb.Fixes
    values: dict
    figures: tb.ImuFigures
    options: tb.Options
    outage: tuple[float, float]
    t_hold: float | None = None

    @property
    def hold(self) -> float:
        """When the states are compared: the last fix before the outage (``t_hold``, else its start)."""
        return self.outage[0] if self.t_hold is None else self.t_hold


def figures_of(values: dict) -> tuple[tb.ImuFigures, bool]:
    """The sensor figures ``FusionComponent`` takes from its parameters, for the textbook filter.

    Returns the figures and whether our filter has scale-factor states (then so does the textbook one).
    """
    nz = params_mod.imu_noise(values)
    es = params_mod.imu_error_states(values)
    figures = tb.ImuFigures(
        gyroscope_noise_density=nz.gyroscope_noise_density,
        gyroscope_random_walk=nz.gyroscope_random_walk,
        accelerometer_noise_density=nz.accelerometer_noise_density,
        accelerometer_random_walk=nz.accelerometer_random_walk,
        gyroscope_bias_sigma=nz.gyroscope_bias_sigma,
        accelerometer_bias_sigma=nz.accelerometer_bias_sigma,
        gyroscope_bias_instability=es.gyroscope_bias_instability,
        accelerometer_bias_instability=es.accelerometer_bias_instability,
        gyroscope_bias_correlation_time=es.gyroscope_bias_correlation_time,
        accelerometer_bias_correlation_time=es.accelerometer_bias_correlation_time,
        gyroscope_scale_sigma=es.gyroscope_scale_sigma,
        accelerometer_scale_sigma=es.accelerometer_scale_sigma,
    )
    return figures, es.n_scale_states > 0


def options_of(values: dict, scale_factors: bool) -> tb.Options:
    """Lever arm and mounting of the parameters, for the textbook filter."""
    return tb.Options(
        scale_factors=scale_factors,
        lever_arm=np.array(values["gnss.lever_arm"], dtype=float),
        mounting_rpy=np.radians(np.array(values["imu.mounting_rpy"], dtype=float)),
    )


def simulated(scenario: str, grade: str, seed: int, duration: float | None = None) -> tuple[Any, Inputs]:
    """A simulated run of ``bench/eval.py`` (its sensors, its extra outage) and its inputs."""
    ev.configure(scenario)
    run = ev.simulate(ev.scenario(grade, duration=duration or SIM_RUNS[scenario]), seed)
    values = ev.fusion_values(run, grade, ev.CONFIGS["default"])
    figures, scale = figures_of(values)
    g = run.gnss
    fixes = tb.Fixes(g.t, g.lat, g.lon, g.alt, g.cov_enu)
    name = f"{scenario} {grade} seed {seed}"
    inputs = Inputs(
        name,
        run.t_imu,
        run.imu.f_ib_b,
        run.imu.w_ib_b,
        fixes,
        values,
        figures,
        options_of(values, scale),
        tuple(ev.OUTAGE),
    )
    return run, inputs


# ------------------------------------------------------------------------------- the filters
@dataclass
class Held:
    """What a filter holds at an instant, in common frames (NED, body FRD for the attitude).

    ``C_b_n`` base_link FRD to NED; ``v`` NED, m/s; ``b_a``, ``b_g`` (m/s^2, rad/s) and the
    scale-factor estimates ``s_a``, ``s_g`` (fractions) in the IMU's frame (FLU); ``sig_psi`` (NED,
    rad), ``sig_v`` (NED), ``sig_ba``, ``sig_bg`` (1-sigma); ``sig_acc`` see :func:`held_errors`.
    """

    lat: float
    lon: float
    h: float
    C_b_n: np.ndarray
    v: np.ndarray
    b_a: np.ndarray
    b_g: np.ndarray
    sig_psi: np.ndarray
    sig_v: np.ndarray
    sig_ba: np.ndarray
    sig_bg: np.ndarray
    sig_acc: np.ndarray | None = None
    s_a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    s_g: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t: float = math.nan  # time of the state, s

    def compensate(self, f: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IMU samples (IMU frame) with the estimated errors removed: ``(x - b) / (1 + s)``."""
        return (f - self.b_a) / (1.0 + self.s_a), (w - self.b_g) / (1.0 + self.s_g)


#: ``-[(C f) x]`` at rest (``C f = (0, 0, -g)``): the velocity error rate of an attitude error.
_TILT_ACC = -tb.skew(np.array([0.0, 0.0, -G0]))


def acceleration_error(psi: np.ndarray, C_b_n: np.ndarray, M: np.ndarray, d_f: np.ndarray) -> np.ndarray:
    """The horizontal acceleration error (NED, m/s^2) an attitude error and a specific-force error make.

    Groves eq. 14.65 at rest: ``dv_dot = -[(C f) x] psi + C df``, with ``psi`` the attitude error
    (estimate against truth, NED) and ``d_f`` the error of the compensated specific force in the
    IMU's frame (``M``: IMU frame to body FRD): the velocity error rate an outage starts with. The
    tilt and the accelerometer error are not separately observable at rest; this is.
    """
    return (_TILT_ACC @ psi + C_b_n @ M @ d_f)[:2]


@dataclass
class Track:
    """A filter's position at the IMU samples (``t``; rad, rad, m) and what it held at the outage start."""

    name: str
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    start: Held | None
    seconds: float = 0.0
    trace: list[Held] = field(default_factory=list)  # what it held at the ``trace_times`` asked for


def _geodetic(r_e: np.ndarray) -> tuple[float, float, float]:
    return tb.ecef_to_geodetic(r_e)


def run_ours(
    inp: Inputs, overrides: dict | None = None, name: str = "ours", every: int = 1, trace_times: tuple = ()
) -> Track:
    """``FusionComponent`` on the inputs, fed as ``bench/eval.py`` and ``insgps replay`` feed it.

    Each IMU sample, then the fixes stamped at or before it. Positions at every ``every``-th
    sample; the state and covariance at the first sample at or after ``inp.hold`` (and each of
    ``trace_times``), after its fixes.
    """
    from insgps_ros.graph.types import (
        COVARIANCE_TYPE_DIAGONAL_KNOWN,
        SERVICE_GPS,
        STATUS_FIX,
        GnssFix,
        ImuSample,
    )

    values = params_mod.parse({**inp.values, **(overrides or {})})
    fc = FusionComponent(values)
    t0 = inp.hold
    fx = inp.fixes
    ok = np.flatnonzero(np.isfinite(fx.lat))
    j = 0
    out_t, out_r = [], []
    start = None
    trace: list[Held] = []
    mounting = np.radians(np.array(values["imu.mounting_rpy"], dtype=float))
    wall = time.perf_counter()
    for k in range(len(inp.t)):
        tk = float(inp.t[k])
        fc.on_imu(ImuSample(tk, inp.f[k], inp.w[k], None, "imu_link"))
        if k % every == 0 and fc.nav is not None:
            out_t.append(tk)
            out_r.append(fc.nav.r_e.copy())
        while j < len(ok) and fx.t[ok[j]] <= tk + 1e-9:
            i = ok[j]
            fc.on_fix(
                GnssFix(
                    float(fx.t[i]),
                    float(fx.lat[i]),
                    float(fx.lon[i]),
                    float(fx.alt[i]),
                    fx.cov_enu[i],
                    COVARIANCE_TYPE_DIAGONAL_KNOWN,
                    STATUS_FIX,
                    SERVICE_GPS,
                    "gnss_link",
                )
            )
            j += 1
        ready = fc.nav is not None and fc.ekf is not None
        if start is None and tk >= t0 - 1e-6 and ready:
            start = _held_ours(fc, mounting)
        if len(trace) < len(trace_times) and tk >= trace_times[len(trace)] - 1e-6 and ready:
            trace.append(_held_ours(fc, mounting))
    seconds = time.perf_counter() - wall
    geo = np.array([_geodetic(r) for r in out_r]) if out_r else np.zeros((0, 3))
    return Track(name, np.array(out_t), geo[:, 0], geo[:, 1], geo[:, 2], start, seconds, trace)


def _held_ours(fc: FusionComponent, mounting_rpy: np.ndarray) -> Held:
    """What ``FusionComponent`` holds: its navigation state (base_link FLU in ECEF), the covariance
    of its velocity and attitude errors (ECEF, rotated here to NED) and of its biases (base_link
    axes: rotated here to the IMU's frame, as the other filters report them)."""
    nav = fc.nav
    L, lam, h = _geodetic(nav.r_e)
    Cen = tb.C_e_n(L, lam)
    Cbi = tb.euler_to_dcm(*mounting_rpy).T  # base_link -> IMU frame
    P = fc.ekf.P

    def sig(sl: slice, C: np.ndarray) -> np.ndarray:
        return np.sqrt(np.diag(C @ P[sl, sl] @ C.T))

    s_a, s_g = (
        np.zeros(3) if getattr(fc, n, None) is None else (Cbi**2) @ np.array(getattr(fc, n))
        for n in ("s_a", "s_g")
    )
    return Held(
        L,
        lam,
        h,
        Cen @ nav.C_b_e @ tb.FLU_FRD,
        Cen @ nav.v_e,
        Cbi @ np.array(fc.b_a),
        Cbi @ np.array(fc.b_g),
        sig(PSI, Cen),
        sig(DV, Cen),
        sig(BA, Cbi),
        sig(BG, Cbi),
        None,
        s_a,
        s_g,
        float(nav.t),
    )


def _held_tb(e: tb.Epoch, M: np.ndarray) -> Held:
    s = np.sqrt(np.diag(e.P))
    J = np.hstack([_TILT_ACC, e.C])[:2]  # acceleration error of [psi, x_ba] (x_ba = truth - estimate)
    idx = np.r_[6:9, 9:12]
    sig_acc = np.sqrt(np.diag(J @ e.P[np.ix_(idx, idx)] @ J.T))
    return Held(
        e.lat,
        e.lon,
        e.h,
        e.C,
        e.v,
        M.T @ e.b_a,
        M.T @ e.b_g,
        s[tb.PSI],
        s[tb.V],
        np.sqrt((M.T**2) @ s[tb.BA] ** 2),
        np.sqrt((M.T**2) @ s[tb.BG] ** 2),
        sig_acc,
        (M.T**2) @ e.s_a,
        (M.T**2) @ e.s_g,
        e.t,
    )


def _held_tb_at(res: tb.Result, t: float) -> Held:
    """What the textbook filter holds at its first IMU sample at or after ``t`` (after that sample's
    updates): the navigation solution there, the sensor estimates and covariance of the last epoch."""
    k = int(np.searchsorted(res.t, t - 1e-9))
    held = _held_tb(res.epoch_at(float(res.t[k])), res.imu_to_body)
    return replace(
        held,
        lat=float(res.lat[k]),
        lon=float(res.lon[k]),
        h=float(res.h[k]),
        C_b_n=res.C_b_n[k],
        v=res.v_ned[k],
        t=float(res.t[k]),
    )


def run_textbook(
    inp: Inputs, init: tb.InitialState, name: str, smoother: bool = False, trace_times: tuple = ()
) -> tuple[Track, tb.Result]:
    """The textbook filter on the inputs from ``init``."""
    wall = time.perf_counter()
    res = tb.run(inp.t, inp.f, inp.w, inp.fixes, init, inp.figures, inp.options, smoother=smoother)
    seconds = time.perf_counter() - wall
    start = _held_tb_at(res, inp.hold)
    trace = [_held_tb_at(res, t) for t in trace_times]
    return Track(name, res.t, res.lat, res.lon, res.h, start, seconds, trace), res


def truth_start(run: Any, inp: Inputs) -> tb.InitialState:
    """The true state at ``t = 0`` (sigmas: 0.5 m, 0.05 m/s, 0.05 deg tilt, 0.5 deg heading)."""
    tr = run.truth
    Cen = tb.C_e_n(tr.lat[0], tr.lon[0])
    return tb.InitialState(
        0.0,
        float(tr.lat[0]),
        float(tr.lon[0]),
        float(tr.alt[0]),
        Cen @ tr.v_e[0],
        Cen @ tr.C_b_e[0] @ tb.FLU_FRD,
        np.full(3, 0.5),
        np.full(3, 0.05),
        np.radians([0.05, 0.05, 0.5]),
    )


def user_start(
    inp: Inputs,
    heading: float,
    heading_sigma: float,
    t_level: float,
    t_from: float | None = None,
    v_ned: np.ndarray | None = None,
    v_sigma: float | None = None,
    tilt_sigma: float | None = None,
) -> tb.InitialState:
    """A start as a user makes it: at ``t_level``, position from the last fix, levelled tilt.

    Tilt from the specific force over ``[t_from, t_level]``, levelled with the gyros carrying the
    attitude through the waves (:func:`textbook_lc.level_in_motion`; the prior correlated with the
    accelerometer bias, plus ``tilt_sigma`` (default ``init.tilt_sigma``) and what the gyro bias
    turns the body by over half the window), the given heading (rad, clockwise from North) and
    sigma, the velocity ``v_ned`` (default at rest) with ``init.velocity_sigma``, the position
    of the last fix at or before ``t_level`` taken back to the IMU by the lever arm, its sigma
    from the fix covariance.
    """
    vals = inp.values
    t_from = float(inp.t[0]) - 1.0 if t_from is None else t_from
    sel = (inp.t > t_from) & (inp.t <= t_level)
    M = tb.imu_to_body(inp.options.mounting_rpy)
    roll, pitch = tb.level_in_motion(inp.t[sel], inp.f[sel] @ M.T, inp.w[sel] @ M.T)
    C = tb.euler_to_dcm(roll, pitch, heading)
    fx = inp.fixes
    ok = np.flatnonzero(np.isfinite(fx.lat) & (fx.t <= t_level + 1e-9))
    i = int(ok[-1])
    lever_n = C @ (tb.FLU_FRD @ inp.options.lever_arm)
    R_N, R_E = tb.radii(float(fx.lat[i]))
    lat = float(fx.lat[i]) - lever_n[0] / (R_N + fx.alt[i])
    lon = float(fx.lon[i]) - lever_n[1] / ((R_E + fx.alt[i]) * math.cos(lat))
    sig_r = np.sqrt(np.diag(tb.ENU_NED @ fx.cov_enu[i] @ tb.ENU_NED))
    v_sigma = float(vals["init.velocity_sigma"]) if v_sigma is None else v_sigma
    tilt = math.radians(float(vals["init.tilt_sigma"])) if tilt_sigma is None else tilt_sigma
    window = float(inp.t[sel][-1] - inp.t[sel][0])
    tilt = math.hypot(tilt, inp.figures.gyroscope_bias_sigma * window / 2.0)
    return tb.InitialState(
        float(inp.t[sel][-1]),
        lat,
        lon,
        float(fx.alt[i]) + lever_n[2],
        np.zeros(3) if v_ned is None else np.asarray(v_ned, dtype=float),
        C,
        sig_r,
        np.full(3, v_sigma),
        np.array([tilt, tilt, heading_sigma]),
        levelled=True,
    )


def sim_user_start(inp: Inputs) -> tb.InitialState:
    """:func:`user_start` with what ``FusionComponent`` is told: ``initial_heading``, its sigma, levelling."""
    v = inp.values
    return user_start(
        inp,
        math.radians(float(v["initial_heading"])),
        math.radians(float(v["init.heading_sigma"])),
        float(v["init.levelling_time"]),
    )


def run_kfgins(
    inp: Inputs, init: tb.InitialState, name: str = "kfgins", trace_times: tuple = ()
) -> Track | None:
    """KF-GINS through the converter outside the repository, or None where it is not installed."""
    if not (KFGINS_BIN.is_file() and KFGINS_CONVERTER.is_file()):
        return None
    sys.path.insert(0, str(KFGINS_CONVERTER.parent))
    import kfgins  # the converter: /tmp/exp_kfgins/kfgins.py (not part of the repository)

    wall = time.perf_counter()
    out = kfgins.run(KFGINS_BIN, inp, init)
    seconds = time.perf_counter() - wall
    M = tb.imu_to_body(inp.options.mounting_rpy)
    start = _held_kf_at(out, inp.hold, M)
    trace = [_held_kf_at(out, t, M) for t in trace_times]
    return Track(name, out["t"], out["lat"], out["lon"], out["h"], start, seconds, trace)


def _held_kf_at(out: dict, t: float, M: np.ndarray) -> Held:
    """What KF-GINS holds at its first output at or after ``t``."""
    k = int(np.searchsorted(out["t"], t - 1e-6))
    s = {key: a[k] for key, a in out["std"].items()}
    return Held(
        out["lat"][k],
        out["lon"][k],
        out["h"][k],
        out["C_b_n"][k],
        out["v"][k],
        M.T @ out["b_a"][k],
        M.T @ out["b_g"][k],
        s["psi"],
        s["v"],
        np.sqrt((M.T**2) @ s["b_a"] ** 2),
        np.sqrt((M.T**2) @ s["b_g"] ** 2),
        None,
        (M.T**2) @ out["s_a"][k],
        (M.T**2) @ out["s_g"][k],
        float(out["t"][k]),
    )


# ---------------------------------------------------------------------------------- metrics
def horizontal_errors(
    track: Track, t_ref: np.ndarray, lat: np.ndarray, lon: np.ndarray, h: np.ndarray, times: list[float]
) -> list[float]:
    """Horizontal error (m) of ``track`` at ``times`` against the reference positions at ``t_ref``.

    The track's sample nearest each time (within 0.05 s) against the reference interpolated
    there; NaN where either is missing.
    """
    out = []
    for t in times:
        k = int(np.argmin(np.abs(track.t - t))) if len(track.t) else -1
        if k < 0 or abs(track.t[k] - t) > 0.05 or not (t_ref[0] <= t <= t_ref[-1]):
            out.append(math.nan)
            continue
        la, lo, hh = (np.interp(t, t_ref, a) for a in (lat, lon, h))
        d = tb.ned_error(track.lat[k], track.lon[k], track.h[k], la, lo, hh)
        out.append(float(math.hypot(d[0], d[1])))
    return out


#: Window before the outage start over which the compensated IMU output is compared, s.
WINDOW = 15.0


@dataclass
class Window:
    """The IMU samples of the :data:`WINDOW` s before the outage start (IMU frame) and the reference's
    view of them: the true specific force and rate (simulation) or the smoothed solution's compensation."""

    f: np.ndarray
    w: np.ndarray
    f_ref: np.ndarray
    w_ref: np.ndarray


def window_of(
    inp: Inputs,
    f_ref: np.ndarray | None = None,
    w_ref: np.ndarray | None = None,
    ref: Held | None = None,
    t: float | None = None,
) -> Window:
    """The window's samples and the reference's view: true outputs (``f_ref``, ``w_ref``) or ``ref``'s."""
    t0 = inp.hold if t is None else t
    sel = (inp.t > t0 - WINDOW) & (inp.t <= t0 + 1e-9)
    f, w = inp.f[sel], inp.w[sel]
    if ref is not None:
        fr, wr = ref.compensate(f, w)
    else:
        fr, wr = f_ref[sel], w_ref[sel]
    return Window(f, w, fr, wr)


def held_errors(held: Held, ref: Held, M: np.ndarray, window: Window) -> dict[str, Any]:
    """Errors of what a filter holds at the outage start against a reference (the truth or a smoothed one).

    ``tilt`` (psi North, East, mrad), ``heading`` (deg), ``v`` (NED, m/s), each with the filter's
    1-sigma (``sig_*``, same units); ``ba`` (mg) and ``bg`` (deg/h): the mean error of the filter's
    compensated IMU output over the :data:`WINDOW` s before the outage (IMU frame): the bias error
    plus what the scale-factor error, and the errors no filter models (misalignment, cross-axis, g-
    sensitivity), make of the motion then: what acts as a bias in the outage; with the bias sigmas.
    ``acc``: the horizontal acceleration error the tilt and ``ba`` make together
    (:func:`acceleration_error`, N, E, mg), its sigma where the filter's full covariance is known in
    our conventions (the textbook's).
    """
    psi = tb.attitude_error(held.C_b_n, ref.C_b_n)
    f_hat, w_hat = held.compensate(window.f, window.w)
    d_f = (f_hat - window.f_ref).mean(axis=0)
    d_w = (w_hat - window.w_ref).mean(axis=0)
    acc = acceleration_error(psi, ref.C_b_n, M, d_f)
    return {
        "acc": (acc / MG).tolist(),
        "sig_acc": None if held.sig_acc is None else (held.sig_acc / MG).tolist(),
        "tilt": (psi[:2] * 1e3).tolist(),
        "sig_tilt": (held.sig_psi[:2] * 1e3).tolist(),
        "heading": float(math.degrees(psi[2])),
        "sig_heading": float(math.degrees(held.sig_psi[2])),
        "v": (held.v - ref.v).tolist(),
        "sig_v": held.sig_v.tolist(),
        "ba": (d_f / MG).tolist(),
        "sig_ba": (held.sig_ba / MG).tolist(),
        "bg": (d_w / DEG_H).tolist(),
        "sig_bg": (held.sig_bg / DEG_H).tolist(),
        "s_a": (held.s_a * 1e6).tolist(),
        "s_g": (held.s_g * 1e6).tolist(),
    }


def true_imu(run: Any) -> tuple[np.ndarray, np.ndarray]:
    """The error-free specific force and rate of a simulated run at its IMU samples, IMU frame."""
    from insgps_ros.sim.trajectory import ideal_imu

    _, f, w = ideal_imu(run.truth)
    C_imu_b = tb.euler_to_dcm(*run.scenario.imu_mounting_rpy).T
    return f @ C_imu_b.T, w @ C_imu_b.T


def coast(inp: Inputs, held: Held, t_end: float) -> tuple[float, float, float]:
    """Free inertial navigation from what a filter holds at the outage start, to ``t_end``.

    The textbook mechanisation (:meth:`textbook_lc.TextbookFilter.mechanise`) from ``held``'s
    position, velocity and attitude with its bias and scale-factor estimates, over the IMU samples
    after ``held.t`` up to ``t_end``; returns the position (rad, rad, m) there.
    """
    t0 = held.t
    M = tb.imu_to_body(inp.options.mounting_rpy)
    ones = np.ones(3)
    init = tb.InitialState(
        t0, held.lat, held.lon, held.h, held.v, held.C_b_n, ones, ones, ones, M @ held.b_a, M @ held.b_g
    )
    kf = tb.TextbookFilter(init, inp.figures, replace(inp.options, scale_factors=True))
    kf.s_a, kf.s_g = (M**2) @ held.s_a, (M**2) @ held.s_g
    for k in range(int(np.searchsorted(inp.t, t0 + 1e-9)), int(np.searchsorted(inp.t, t_end + 1e-9))):
        kf.mechanise(*kf.compensate(inp.f[k], inp.w[k]), float(inp.t[k]) - kf.t)
        kf.t = float(inp.t[k])
    return kf.L, kf.lam, kf.h


#: What :func:`attribution` swaps: name -> the :class:`Held` fields (the attitude split in two; the
#: tilt and the accelerometer bias also together: only their sum, the acceleration error, is observable).
SWAPS = {
    "position": ("lat", "lon", "h"),
    "velocity": ("v",),
    "tilt": (),
    "heading": (),
    "accel bias": ("b_a",),
    "tilt + accel bias": ("b_a",),
    "gyro bias": ("b_g",),
    "accel scale": ("s_a",),
    "gyro scale": ("s_g",),
}


def attribution(
    inp: Inputs, a: Held, b: Held, t_end: float, ref: tuple[float, float, float]
) -> dict[str, float]:
    """Which held states make filter ``a``'s outage error differ from ``b``'s.

    ``a`` coasted through the outage (:func:`coast`) as it is, and with one of its states at a time
    replaced by ``b``'s (the tilt and the heading separately: ``b``'s attitude against ``a``'s split
    into its North/East and Down parts), and ``b`` coasted; the horizontal error (m) at ``t_end``
    against the reference position ``ref``. That ``a`` coasted reproduces ``a``'s own error says its
    propagation through the outage is the textbook's; what a swap changes is what that state costs
    ``a`` (the swaps interact: they do not add up).
    """

    def err(h: Held) -> float:
        d = tb.ned_error(*coast(inp, h, t_end), *ref)
        return float(math.hypot(d[0], d[1]))

    out = {"as held": err(a)}
    psi = tb.attitude_error(b.C_b_n, a.C_b_n)
    for name, names in SWAPS.items():
        h = replace(a)
        for f in names:
            setattr(h, f, getattr(b, f))
        if name in ("tilt", "tilt + accel bias"):
            h.C_b_n = tb.rodrigues(np.array([psi[0], psi[1], 0.0])) @ a.C_b_n
        elif name == "heading":
            h.C_b_n = tb.rodrigues(np.array([0.0, 0.0, psi[2]])) @ a.C_b_n
        out[name] = err(h)
    out["all of b's"] = err(b)
    return out


def truth_held(run: Any, t: float) -> Held:
    """The truth at ``t`` as a :class:`Held` (the sensor biases of the sample stamped ``t``), sigmas zero."""
    tr = run.truth
    k = round(t * run.scenario.profile.rate)
    Cen = tb.C_e_n(tr.lat[k], tr.lon[k])
    z = np.zeros(3)
    return Held(
        float(tr.lat[k]),
        float(tr.lon[k]),
        float(tr.alt[k]),
        Cen @ tr.C_b_e[k] @ tb.FLU_FRD,
        Cen @ tr.v_e[k],
        run.imu.b_a[k - 1].copy(),
        run.imu.b_g[k - 1].copy(),
        z,
        z,
        z,
        z,
    )


# ------------------------------------------------------------------------------- simulation
def checkpoint_times(t0: float, t1: float, dt: float) -> list[float]:
    """Times of the outage checkpoints: one IMU sample after ``t0`` and before ``t1``, and in between.

    The last fix before the outage is at ``t0`` and the first after it at ``t1``; a filter's
    output at the IMU sample stamped with a fix may be before or after its update (ours is
    before, the textbook's and KF-GINS's after), so the ends are taken one sample inside: every
    filter has taken the fix at ``t0`` and none the one at ``t1``.
    """
    inner = [t0 + c for c in CHECKPOINTS if 0.0 < c < t1 - t0 - 0.5 * dt]
    return [t0 + dt, *inner, t1 - dt]


def sim_case(
    scenario: str, grade: str, seed: int, kfgins: bool = True, tight: bool = True, trace: bool = False
) -> dict[str, Any]:
    """Every filter on one simulated run: errors in the outage and what each holds at its start.

    ``trace``: also what each holds every :data:`TRACE_EVERY` s before the outage (:func:`trace_rows`).
    """
    run, inp = simulated(scenario, grade, seed)
    t0, t1 = inp.outage
    times = checkpoint_times(t0, t1, 1.0 / run.scenario.profile.rate)
    tt = (*(float(t) for t in np.arange(TRACE_EVERY, t0, TRACE_EVERY)), t0) if trace else ()
    tracks = [run_ours(inp, trace_times=tt)]
    if tight:
        tracks.append(run_ours(inp, {"init.heading_sigma": 0.1, "init.velocity_sigma": 0.05}, "ours-tight"))
    tracks.append(run_textbook(inp, truth_start(run, inp), "tb-truth", trace_times=tt)[0])
    user = sim_user_start(inp)
    tracks.append(run_textbook(inp, user, "tb-user", trace_times=tt)[0])
    if kfgins:
        kt = run_kfgins(inp, user, trace_times=tt)
        if kt is not None:
            tracks.append(kt)
    tr = run.truth
    ref = truth_held(run, t0)
    M = tb.imu_to_body(inp.options.mounting_rpy)
    window = window_of(inp, *true_imu(run))
    rows = []
    for trk in tracks:
        err = horizontal_errors(trk, tr.t, tr.lat, tr.lon, tr.alt, times)
        # At the sample stamped with the first fix after the outage, as each filter outputs it (ours
        # before that fix's update, the textbook and KF-GINS after it): not comparable, shown only to
        # make the difference visible.
        at_fix = horizontal_errors(trk, tr.t, tr.lat, tr.lon, tr.alt, [t1])[0]
        rows.append(
            {
                "filter": trk.name,
                "times": [t - t0 for t in times],
                "h_err": err,
                "at_fix_output": at_fix,
                "held": held_errors(trk.start, ref, M, window) if trk.start else None,
                "seconds": trk.seconds,
            }
        )
    by_name = {trk.name: trk for trk in tracks}
    k_end = round(times[-1] * run.scenario.profile.rate)
    ref_end = (float(tr.lat[k_end]), float(tr.lon[k_end]), float(tr.alt[k_end]))
    return {
        "run": inp.name,
        "scenario": scenario,
        "grade": grade,
        "seed": seed,
        "outage": [t0, t1],
        "rows": rows,
        "attribution": attribution(inp, by_name["ours"].start, by_name["tb-user"].start, times[-1], ref_end),
        "trace": trace_rows(run, inp, tracks, tt) if trace else None,
    }


#: Interval of the traces (``--trace``), s.
TRACE_EVERY = 100.0


def trace_rows(run: Any, inp: Inputs, tracks: list[Track], times: tuple) -> dict[str, list[dict]]:
    """Per filter, what it held at ``times`` against the truth: heading error and its sigma (deg), the
    z gyro's effective error (deg/h) and scale-factor error (ppm), and the acceleration error (mg)."""
    f_true, w_true = true_imu(run)
    s_g_true = np.diag(run.imu.M_g) * 1e6
    out: dict[str, list[dict]] = {}
    for trk in tracks:
        rows = []
        for t, held in zip(times, trk.trace, strict=False):
            e = held_errors(
                held,
                truth_held(run, held.t),
                tb.imu_to_body(inp.options.mounting_rpy),
                window_of(inp, f_true, w_true, t=held.t),
            )
            rows.append(
                {
                    "t": t,
                    "heading": e["heading"],
                    "sig_heading": e["sig_heading"],
                    "bg_z": e["bg"][2],
                    "sig_bg_z": e["sig_bg"][2],
                    "sg_z": e["s_g"][2] - s_g_true[2],
                    "acc": e["acc"],
                }
            )
        out[trk.name] = rows
    return out


def trace_markdown(case: dict[str, Any]) -> str:
    """The trace of one case: heading error (sigma), deg, and z gyro scale-factor error, ppm, per filter."""
    tr = case.get("trace")
    if not tr:
        return ""
    times = [r["t"] for r in next(iter(tr.values()))]
    lines = [
        f"{case['run']}: heading error deg (1-sigma) / z gyro scale-factor error ppm, at t =",
        "",
        "| filter | " + " | ".join(f"{t:.0f} s" for t in times) + " |",
        "|---|" + "---|" * len(times),
    ]
    for name, rows in tr.items():
        cells = [f"{r['heading']:.2f} ({r['sig_heading']:.2f}) / {r['sg_z']:.0f}" for r in rows]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ Husky
@dataclass
class Recording:
    """The Husky bag's IMU samples and fixes (times relative to the bag start, s)."""

    t: np.ndarray
    f: np.ndarray
    w: np.ndarray
    fixes: tb.Fixes
    t_bag: float  # bag start, s (absolute)


def read_recording(bag: Path, imu_topic: str, gnss_topic: str) -> Recording:
    """IMU samples and fixes of a rosbag2 bag (the project's reader and CDR codecs)."""
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.cdr import fix_from_cdr, imu_from_cdr

    imu, fixes = [], []
    with BagReader(bag) as r:
        t_bag = r.start_ns * 1e-9
        for topic, _, data in r.raw_messages([imu_topic, gnss_topic]):
            if topic == imu_topic:
                s = imu_from_cdr(data)
                imu.append((s.t, *s.f_ib_b, *s.w_ib_b))
            else:
                fx = fix_from_cdr(data)
                if fx.is_valid():
                    fixes.append((fx.t, fx.lat_rad, fx.lon_rad, fx.alt_m, *fx.cov_enu.ravel()))
    a, b = np.array(imu), np.array(fixes)
    a = a[np.argsort(a[:, 0], kind="stable")]
    fx = tb.Fixes(b[:, 0] - t_bag, b[:, 1], b[:, 2], b[:, 3], b[:, 4:13].reshape(-1, 3, 3))
    return Recording(a[:, 0] - t_bag, a[:, 1:4], a[:, 4:7], fx, t_bag)


def rest_figures(
    rec: Recording, base: tb.ImuFigures, window: tuple[float, float] = HUSKY_REST
) -> tuple[tb.ImuFigures, dict]:
    """Noise densities estimated from the data at rest (the bias figures of ``base`` kept).

    White-noise density = sample standard deviation x sqrt(sampling interval), per axis. The gyro
    x axis carries a ~6 Hz oscillation at rest (not white), so the gyro density is taken from the
    y and z axes; the accelerometer density from all three (the largest).
    """
    sel = (rec.t >= window[0]) & (rec.t <= window[1])
    dt = float(np.median(np.diff(rec.t[sel])))
    sf = rec.f[sel].std(axis=0, ddof=1) * math.sqrt(dt)
    sw = rec.w[sel].std(axis=0, ddof=1) * math.sqrt(dt)
    fig = replace(
        base, accelerometer_noise_density=float(sf.max()), gyroscope_noise_density=float(sw[1:].max())
    )
    return fig, {
        "samples": int(sel.sum()),
        "dt": dt,
        "accel_density": sf.tolist(),
        "gyro_density": sw.tolist(),
    }


def husky_inputs(
    rec: Recording,
    values: dict,
    cut: tuple[float, float],
    figures: tb.ImuFigures | None = None,
    label: str = "husky.yaml",
) -> Inputs:
    """Inputs of one Husky cut: fixes in ``[cut)`` withheld (times absolute for FusionComponent)."""
    fig, scale = figures_of(values)
    fig = figures or fig
    fx = rec.fixes
    keep = ~((fx.t >= cut[0]) & (fx.t < cut[1]))
    fixes = tb.Fixes(fx.t[keep] + rec.t_bag, fx.lat[keep], fx.lon[keep], fx.alt[keep], fx.cov_enu[keep])
    last = float(fx.t[keep][fx.t[keep] < cut[0]][-1]) + rec.t_bag  # the last fix before the cut
    return Inputs(
        f"husky cut {cut[0]:.0f} s ({label})",
        rec.t + rec.t_bag,
        rec.f,
        rec.w,
        fixes,
        values,
        fig,
        options_of(values, scale),
        (cut[0] + rec.t_bag, cut[1] + rec.t_bag),
        last,
    )


def husky_user_start(inp: Inputs, t_from: float, window: float = 4.0) -> tb.InitialState:
    """The textbook start on the Husky: heading and velocity from the GNSS course over ``window`` s.

    The robot drives at about 1 m/s from the first second (no rest to level at): the tilt is
    levelled over the same window while driving (1 deg 1-sigma besides the accelerometer-bias
    part), heading sigma 5 deg, velocity sigma 0.2 m/s.
    """
    fx = inp.fixes
    sel = np.flatnonzero((fx.t >= t_from) & (fx.t <= t_from + window) & np.isfinite(fx.lat))
    a, b = sel[0], sel[-1]
    d = tb.ned_error(fx.lat[b], fx.lon[b], fx.alt[b], fx.lat[a], fx.lon[a], fx.alt[a])
    v = d / (fx.t[b] - fx.t[a])
    v[2] = 0.0
    heading = math.atan2(v[1], v[0])
    return user_start(
        inp,
        heading,
        math.radians(5.0),
        float(fx.t[b]),
        t_from=float(fx.t[a]),
        v_ned=v,
        v_sigma=0.2,
        tilt_sigma=math.radians(1.0),
    )


def husky_case(
    rec: Recording, values: dict, start: float, figures: tb.ImuFigures | None, label: str, kfgins: bool = True
) -> dict[str, Any]:
    """Every filter on one Husky cut: errors against the withheld fixes, states against the smoothed one."""
    cut = (start, start + HUSKY_CUT_LENGTH)
    inp = husky_inputs(rec, values, cut, figures, label)
    t0 = inp.outage[0]
    fx = rec.fixes
    inside = np.flatnonzero((fx.t >= cut[0]) & (fx.t < cut[1]))
    # Reference: the withheld fixes (antenna positions; the lever arm of husky.yaml is zero).
    t_ref = fx.t[inside] + rec.t_bag
    times = sorted({*(t0 + c for c in CHECKPOINTS if c < HUSKY_CUT_LENGTH), float(t_ref[-1])})
    times = [min(t_ref, key=lambda x: abs(x - t)) for t in times]  # at the withheld fix epochs
    tracks = [run_ours(inp)]
    user = husky_user_start(inp, float(inp.t[0]))
    tb_track, _ = run_textbook(inp, user, "tb-user")
    tracks.append(tb_track)
    if kfgins:
        kt = run_kfgins(inp, user)
        if kt is not None:
            tracks.append(kt)
    # Whole-data reference: the textbook filter over every fix, smoothed, at the outage start.
    whole = replace(inp, fixes=tb.Fixes(fx.t + rec.t_bag, fx.lat, fx.lon, fx.alt, fx.cov_enu))
    res = tb.run(whole.t, whole.f, whole.w, whole.fixes, user, whole.figures, whole.options, smoother=True)
    sm = tb.rts_smooth(res)
    k = int(np.searchsorted([e.t for e in res.epochs], inp.hold + 1e-9)) - 1  # the last fix before the cut
    ref = _held_tb(sm[k], res.imu_to_body)
    M = res.imu_to_body
    window = window_of(inp, ref=ref)
    rows = []
    for trk in tracks:
        err = horizontal_errors(trk, t_ref, fx.lat[inside], fx.lon[inside], fx.alt[inside], times)
        rows.append(
            {
                "filter": trk.name,
                "times": [t - t0 for t in times],
                "h_err": err,
                "held": held_errors(trk.start, ref, M, window) if trk.start else None,
                "seconds": trk.seconds,
            }
        )
    rows.append(
        {
            "filter": "smoothed (reference)",
            "times": [],
            "h_err": [],
            "held": held_errors(ref, ref, M, window)
            | {
                "sig_acc": (ref.sig_acc / MG).tolist(),
                "sig_tilt": (ref.sig_psi[:2] * 1e3).tolist(),
                "sig_heading": math.degrees(ref.sig_psi[2]),
                "sig_v": ref.sig_v.tolist(),
                "sig_ba": (ref.sig_ba / MG).tolist(),
                "sig_bg": (ref.sig_bg / DEG_H).tolist(),
            },
            "seconds": 0.0,
        }
    )
    return {
        "run": inp.name,
        "figures": label,
        "outage": [start, start + HUSKY_CUT_LENGTH],
        "rows": rows,
        "smoothed": {"b_a": (ref.b_a / MG).tolist(), "b_g": (ref.b_g / DEG_H).tolist()},
        "attribution": attribution(
            inp,
            tracks[0].start,
            tracks[1].start,
            times[-1],
            (fx.lat[inside][-1], fx.lon[inside][-1], fx.alt[inside][-1]),
        ),
    }


# ---------------------------------------------------------------------------------- report
def _fmt(v: Any, nd: int = 2) -> str:
    if isinstance(v, list):
        return "/".join(_fmt(x, nd) for x in v)
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def case_markdown(case: dict[str, Any]) -> str:
    """One run's table: horizontal errors in the outage, what each filter holds at its start (sigma)."""
    rows = case["rows"]
    times = next((r["times"] for r in rows if r["times"]), [])
    head = " / ".join(f"{t:.0f}" for t in times)
    lines = [
        f"**{case['run']}**, outage {case['outage'][0]:.0f}-{case['outage'][1]:.0f} s",
        "",
        f"| filter | horizontal error at {head} s (m) | acceleration error N/E mg (1-sigma) "
        "| tilt N/E mrad (1-sigma) | heading deg (1-sigma) "
        "| velocity N/E/D m/s (1-sigma) | accel bias x/y/z mg (1-sigma) | gyro bias x/y/z deg/h (1-sigma) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        h = r["held"]
        cells = [r["filter"], _fmt(r["h_err"])]
        if h is None:
            cells += [""] * 6
        else:
            sa = h.get("sig_acc")
            cells += [
                f"{_fmt(h['acc'], 2)}" + (f" ({_fmt(sa, 2)})" if sa else ""),
                f"{_fmt(h['tilt'], 3)} ({_fmt(h['sig_tilt'], 3)})",
                f"{_fmt(h['heading'], 3)} ({_fmt(h['sig_heading'], 3)})",
                f"{_fmt(h['v'], 3)} ({_fmt(h['sig_v'], 3)})",
                f"{_fmt(h['ba'], 3)} ({_fmt(h['sig_ba'], 3)})",
                f"{_fmt(h['bg'], 1)} ({_fmt(h['sig_bg'], 1)})",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FILTER_ORDER = ("ours", "ours-tight", "tb-truth", "tb-user", "kfgins")


def summary_markdown(cases: list[dict[str, Any]], key: str = "end") -> str:
    """Mean horizontal error per (run group, filter) over the seeds (or cuts).

    ``key``: ``end`` the error one sample before the first fix after the outage (every filter
    without it); ``at_fix_output`` the filters' output at the sample stamped with that fix.
    """
    groups: dict[tuple[str, str], dict[str, list[float]]] = {}
    for c in cases:
        group = (c.get("scenario", "husky"), c.get("grade", c.get("figures", "")))
        for r in c["rows"]:
            v = r["h_err"][-1] if key == "end" and r["h_err"] else r.get(key)
            if v is not None:
                groups.setdefault(group, {}).setdefault(r["filter"], []).append(v)
    names = sorted(
        {n for g in groups.values() for n in g},
        key=lambda n: FILTER_ORDER.index(n) if n in FILTER_ORDER else 9,
    )
    lines = ["| run | IMU / figures | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for (sc, grade), g in groups.items():
        cells = [f"{np.mean(g[n]):.2f} (n={len(g[n])})" if g.get(n) else "" for n in names]
        lines.append(f"| {sc} | {grade} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def attribution_markdown(cases: list[dict[str, Any]]) -> str:
    """Per case: ours's end-of-outage error, ours coasted from what it holds at the outage start, and
    coasted with one of the textbook filter's (``tb-user``'s) states instead (:func:`attribution`), m."""
    names = ["as held", *SWAPS, "all of b's"]
    head = ["ours", "ours coasted", *(f"with tb-user's {n}" for n in SWAPS), "tb-user coasted", "tb-user"]
    lines = ["| run | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for c in cases:
        a = c.get("attribution")
        if not a:
            continue
        own = {r["filter"]: r["h_err"][-1] for r in c["rows"] if r["h_err"]}
        cells = [
            f"{own.get('ours', math.nan):.2f}",
            *(f"{a[n]:.2f}" for n in names),
            f"{own.get('tb-user', math.nan):.2f}",
        ]
        lines.append(f"| {c['run']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", action="store_true", help="the simulated runs")
    ap.add_argument("--husky", action="store_true", help="the Husky recording")
    ap.add_argument("--scenarios", nargs="+", default=list(SIM_RUNS), choices=list(SIM_RUNS))
    ap.add_argument("--grades", nargs="+", default=["tactical", "industrial", "consumer"])
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    ap.add_argument("--cuts", nargs="+", type=float, default=list(HUSKY_CUTS))
    ap.add_argument("--bag", type=Path, default=HUSKY_BAG, help=f"the Husky recording (default {HUSKY_BAG})")
    ap.add_argument("--no-kfgins", action="store_true")
    ap.add_argument("--no-tight", action="store_true", help="skip ours-tight")
    ap.add_argument(
        "--trace", action="store_true", help=f"also what each filter holds every {TRACE_EVERY:.0f} s"
    )
    ap.add_argument(
        "-j", "--jobs", type=int, default=1, help="worker processes (default 1: the cores are shared)"
    )
    ap.add_argument("--json", default=None, help="write every case here (JSON lines, appended as they end)")
    ap.add_argument(
        "--from-json", nargs="+", default=None, help="only print the summaries of these JSON-lines files"
    )
    a = ap.parse_args(argv)
    if a.from_json:
        cases = [json.loads(line) for path in a.from_json for line in open(path) if line.strip()]
        print(summaries(cases))
        return 0
    if not (a.sim or a.husky):
        a.sim = a.husky = True
    cases: list[dict[str, Any]] = []
    log = open(a.json, "a") if a.json else None

    def done(case: dict[str, Any]) -> None:
        cases.append(case)
        print(case_markdown(case), "\n", flush=True)
        if case.get("trace"):
            print(trace_markdown(case), "\n", flush=True)
        if log is not None:
            log.write(json.dumps(case) + "\n")
            log.flush()

    wall = time.perf_counter()
    if a.sim:
        jobs = [
            (s, g, seed, not a.no_kfgins, not a.no_tight, a.trace)
            for s in a.scenarios
            for seed in range(a.seeds)
            for g in a.grades
        ]
        if a.jobs > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(a.jobs) as pool:
                for case in pool.map(_sim_job, jobs):
                    done(case)
        else:
            for job in jobs:
                done(_sim_job(job))
    if a.husky:
        rec = read_recording(a.bag, "/imu/data", "/fix")
        values = params_mod.load_params(HUSKY_PARAMS)
        values = params_mod.parse({**values, "ins.mode": "internal"})
        base, _ = figures_of(values)
        rest, info = rest_figures(rec, base)
        print(f"Husky at rest {HUSKY_REST[0]:.0f}-{HUSKY_REST[1]:.0f} s: {info}")
        rest_values = params_mod.parse(
            {
                **values,
                "imu.accelerometer_noise_density": rest.accelerometer_noise_density,
                "imu.gyroscope_noise_density": rest.gyroscope_noise_density,
            }
        )
        for label, vals, fig in (("husky.yaml", values, None), ("at rest", rest_values, rest)):
            for s in a.cuts:
                done(husky_case(rec, vals, s, fig, label, not a.no_kfgins))
    if log is not None:
        log.close()
    print(summaries(cases))
    print(f"\n{time.perf_counter() - wall:.0f} s")
    return 0


def summaries(cases: list[dict[str, Any]]) -> str:
    """The summary tables of the cases."""
    out = ["Mean horizontal error at the end of the outage (one IMU sample before the first fix after it), m"]
    out.append(summary_markdown(cases))
    if any("at_fix_output" in r for c in cases for r in c["rows"]):
        out.append(
            "\nThe same at the sample stamped with that fix, as each filter outputs it (ours before the fix's"
        )
        out.append("update, the textbook and KF-GINS after it: not comparable), m")
        out.append(summary_markdown(cases, "at_fix_output"))
    out.append(
        "\nAt the outage start: horizontal acceleration error |N, E| (mg) / heading error (deg), per case"
    )
    out.append(held_markdown(cases))
    out.append(
        "\nWhat ours holds at the outage start, coasted through it, with one state at a time from tb-user, m"
    )
    out.append(attribution_markdown(cases))
    return "\n".join(out)


def held_markdown(cases: list[dict[str, Any]]) -> str:
    """Per case and filter: the horizontal acceleration error (norm, mg) and the heading error (deg) at the
    outage start, against the truth or the smoothed solution: what the outage error grows from."""
    names = sorted(
        {
            r["filter"]
            for c in cases
            for r in c["rows"]
            if r["held"] and not r["filter"].startswith("smoothed")
        },
        key=lambda n: FILTER_ORDER.index(n) if n in FILTER_ORDER else 9,
    )
    lines = ["| run | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in cases:
        held = {r["filter"]: r["held"] for r in c["rows"] if r["held"]}
        cells = []
        for n in names:
            h = held.get(n)
            cells.append(f"{math.hypot(*h['acc']):.2f} / {h['heading']:+.2f}" if h else "")
        lines.append(f"| {c['run']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _sim_job(job: tuple) -> dict[str, Any]:
    try:
        os.nice(5)
    except OSError:
        pass
    return sim_case(*job)


if __name__ == "__main__":
    sys.exit(main())
