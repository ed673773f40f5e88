"""Scenarios: YAML files under ``config/scenarios/`` and the simulation of a run.

A scenario file (angles in deg and deg/s, the rest SI)::

    name: paper_square
    base: other_scenario          # optional: start from another scenario, then override
    duration: 240.0               # s
    imu_rate: 100.0               # Hz
    start: {lat: 59.9, lon: 10.7, alt: 0.0, heading: 90.0, speed: 0.0}
    pulses:                       # smooth body-frame manoeuvres (raised-cosine edges)
      - {start: 5, end: 15, surge_accel: 0.5}          # m/s^2
      - {start: 55, end: 65, yaw_rate: 10.0}           # deg/s, positive turns left
    waves:                        # wave-induced motion: one entry per component
      - {period: 8.0, roll: 4.0, pitch: 1.5, heave: 0.5, phase: 0.0}
    current: {east: 0.3, north: -0.1}  # m/s, water current: over ground = through the water + this
    lever_arm: [0.0, 0.0, 2.5]    # m, IMU origin -> antenna, body FLU
    imu_mounting_rpy: [0, 0, 0]   # deg, the IMU's roll, pitch, yaw in the body frame
    imu: {grade: industrial}       # bias_instability: true adds the grade's Gauss-Markov bias
    gnss: {rate_hz: 1.0, sigma_h: 5.0, sigma_v: 8.0, correlated_sigma_h: 0.0,
           correlated_sigma_v: 0.0, correlation_time: 60.0, outages: [[20, 35]],
           no_fix_probability: 0.0,
           jumps: [[600, 610, 20.0, 15.0, 0.0]],   # multipath: s, s, m east, north, up
           velocity_sigma: 0.0}   # m/s per ENU axis, Doppler velocity; 0: none
    initial_error: {position: 3.0, velocity: 0.1, tilt: 0.05, heading: 0.5}  # m, m/s, deg, deg
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from insgps_ros.nav.earth import OMEGA_IE_E, C_n_e, ecef_to_geodetic
from insgps_ros.nav.imu_model import GRADES, ImuErrorModel, ImuOutput, corrupt
from insgps_ros.nav.rotation import euler_to_dcm, rotvec_to_dcm
from insgps_ros.nav.strapdown import NavState
from insgps_ros.paths import config_dir
from insgps_ros.sim.gnss import GnssErrorModel, GnssFixes, fix_times, simulate_gnss
from insgps_ros.sim.trajectory import MotionProfile, Pulse, Truth, Wave, ideal_imu, make_trajectory

SCENARIO_DIR = config_dir() / "scenarios"
#: Topic of the simulated GNSS velocity (``insgps simulate`` with ``gnss.velocity_sigma > 0``).
GNSS_VELOCITY_TOPIC = "/gps/vel"


@dataclass(frozen=True)
class InitialError:
    """1-sigma errors of the initial navigation solution given to the filters.

    Roll and pitch are not drawn: they come from levelling the simulated
    (biased) accelerometers over ``levelling_time``, as a real start at a quay
    does, so the tilt error is the one that cancels the horizontal
    accelerometer error at the start (see :func:`level`).

    Attributes
    ----------
    position : float
        Per axis, m.
    velocity : float
        Per axis, m/s.
    heading : float
        Yaw, rad.
    levelling_time : float
        Averaging window of the levelling, s.
    """

    position: float = 3.0
    velocity: float = 0.1
    heading: float = np.deg2rad(0.5)
    levelling_time: float = 1.0


@dataclass(frozen=True)
class Scenario:
    """A complete simulated run: motion, sensors and the initial uncertainty."""

    name: str
    profile: MotionProfile
    lever_arm_b: tuple[float, float, float]
    imu: ImuErrorModel
    gnss: GnssErrorModel
    initial_error: InitialError
    imu_mounting_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad, IMU in the body frame


@dataclass
class SimulatedRun:
    """Output of :func:`simulate`.

    Attributes
    ----------
    scenario : Scenario
    truth : Truth
        Truth of the IMU origin at ``truth.t`` (IMU rate, ``t[0] = 0``).
    t_imu : ndarray, shape (N,)
        IMU sample times ``truth.t[1:]``, s.
    imu : ImuOutput
        Measured IMU output and the true sensor errors.
    gnss : GnssFixes
        Simulated fixes of the antenna.
    r_ant_e : ndarray, shape (M, 3)
        True antenna ECEF position at the fix times, m.
    initial : NavState
        Perturbed initial solution at ``t = 0``, drawn from ``scenario.initial_error``.
    v_ant_e : ndarray, shape (M, 3)
        True antenna ECEF velocity (relative to the Earth) at the fix times, m/s
        (:func:`antenna_velocity`).
    """

    scenario: Scenario
    truth: Truth
    t_imu: NDArray
    imu: ImuOutput
    gnss: GnssFixes
    r_ant_e: NDArray
    initial: NavState
    v_ant_e: NDArray | None = None


def _merge(base: dict, override: dict) -> dict:
    """Recursive dict merge: ``override`` wins; lists are replaced, not merged."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_scenario_dict(name_or_path: str | Path) -> dict[str, Any]:
    """Read a scenario YAML (by name from ``config/scenarios`` or by path), resolving ``base``."""
    path = Path(name_or_path)
    if not path.suffix:
        path = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"scenario {name_or_path!r} not found; known scenarios: {', '.join(known)}")
    data = yaml.safe_load(path.read_text()) or {}
    if "base" in data:
        data = _merge(load_scenario_dict(data.pop("base")), data)
    data.setdefault("name", path.stem)
    return data


def scenario_from_dict(d: dict[str, Any]) -> Scenario:
    """Build a :class:`Scenario` from its YAML mapping (units as in the module docstring)."""
    rad = np.deg2rad
    start = d.get("start", {})
    pulses = tuple(
        Pulse(
            start=float(p["start"]),
            end=float(p["end"]),
            surge_accel=float(p.get("surge_accel", 0.0)),
            sway_accel=float(p.get("sway_accel", 0.0)),
            yaw_rate=rad(float(p.get("yaw_rate", 0.0))),
            ramp=float(p.get("ramp", 1.0)),
        )
        for p in d.get("pulses", [])
    )
    waves = tuple(
        Wave(
            period=float(w["period"]),
            roll=rad(float(w.get("roll", 0.0))),
            pitch=rad(float(w.get("pitch", 0.0))),
            heave=float(w.get("heave", 0.0)),
            phase=float(w.get("phase", 0.0)),
        )
        for w in d.get("waves", [])
    )
    profile = MotionProfile(
        duration=float(d["duration"]),
        rate=float(d.get("imu_rate", 100.0)),
        lat=rad(float(start.get("lat", 0.0))),
        lon=rad(float(start.get("lon", 0.0))),
        alt=float(start.get("alt", 0.0)),
        heading=rad(float(start.get("heading", 0.0))),
        speed=float(start.get("speed", 0.0)),
        pulses=pulses,
        waves=waves,
        current=(float(d.get("current", {}).get("east", 0.0)), float(d.get("current", {}).get("north", 0.0))),
    )
    gnss = dict(d.get("gnss", {}))
    gnss["outages"] = tuple(tuple(float(x) for x in o) for o in gnss.get("outages", ()))
    gnss["jumps"] = tuple(tuple(float(x) for x in j) for j in gnss.get("jumps", ()))
    ie = d.get("initial_error", {})
    initial_error = InitialError(
        position=float(ie.get("position", InitialError.position)),
        velocity=float(ie.get("velocity", InitialError.velocity)),
        heading=rad(float(ie["heading"])) if "heading" in ie else InitialError.heading,
        levelling_time=float(ie.get("levelling_time", InitialError.levelling_time)),
    )
    lever = tuple(float(x) for x in d.get("lever_arm", (0.0, 0.0, 0.0)))
    return Scenario(
        name=str(d.get("name", "scenario")),
        profile=profile,
        lever_arm_b=(lever[0], lever[1], lever[2]),
        imu_mounting_rpy=tuple(rad(float(x)) for x in d.get("imu_mounting_rpy", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
        imu=replace(
            ImuErrorModel.preset(d.get("imu", {}).get("grade", "industrial")),
            bias_instability=bool(d.get("imu", {}).get("bias_instability", False)),
        ),
        gnss=GnssErrorModel(**gnss),
        initial_error=initial_error,
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario by name (``config/scenarios/NAME.yaml``) or path."""
    return scenario_from_dict(load_scenario_dict(name_or_path))


def level(C_b_e: NDArray, f_meas_b: NDArray, f_true_b: NDArray) -> NDArray:
    """Attitude after levelling: tilt ``C_b_e`` so the measured specific force lines up with the true one.

    Parameters
    ----------
    C_b_e : ndarray, shape (3, 3)
        True attitude.
    f_meas_b, f_true_b : ndarray, shape (3,)
        Mean measured and true specific force over the levelling window, body, m/s^2.

    Returns
    -------
    ndarray, shape (3, 3)
        ``C_hat_b_e = R C_b_e``, with ``R`` the smallest rotation taking
        ``C_b_e f_meas_b`` onto the direction of ``C_b_e f_true_b``.
    """
    a, b = C_b_e @ f_meas_b, C_b_e @ f_true_b
    axis = np.cross(a, b)
    angle = np.arctan2(np.linalg.norm(axis), a @ b)
    return rotvec_to_dcm(axis / max(np.linalg.norm(axis), 1e-300) * angle) @ C_b_e


def perturb_initial(
    truth: Truth, f_meas_b: NDArray, f_true_b: NDArray, error: InitialError, rng: np.random.Generator
) -> NavState:
    """Initial solution: truth plus drawn position, velocity and heading errors, levelled attitude.

    Parameters
    ----------
    truth : Truth
    f_meas_b, f_true_b : ndarray, shape (N, 3)
        Measured and true specific force at the IMU samples, m/s^2.
    error : InitialError
    rng : numpy.random.Generator
    """
    truth0 = truth.state(0)
    lat, lon, _ = ecef_to_geodetic(truth0.r_e)
    C = C_n_e(lat, lon)
    d_r = C @ (error.position * rng.standard_normal(3))
    d_v = C @ (error.velocity * rng.standard_normal(3))
    n = max(1, round(error.levelling_time * (len(truth.t) - 1) / (truth.t[-1] - truth.t[0])))
    C_level = level(truth0.C_b_e, f_meas_b[:n].mean(axis=0), f_true_b[:n].mean(axis=0))
    d_heading = C @ np.array([0.0, 0.0, error.heading * rng.standard_normal()])
    return NavState(truth0.t, truth0.r_e + d_r, truth0.v_e + d_v, rotvec_to_dcm(d_heading) @ C_level)


def antenna_velocity(truth: Truth, w_ib_b: NDArray, lever_arm_b: ArrayLike, k: NDArray) -> NDArray:
    """True antenna velocity over ground at truth samples ``k``, ECEF, m/s.

    Groves eq. 14.105 without errors (the same form as the filter's velocity
    measurement): ``v_ea^e = v_eb^e + C_b^e (w_ib^b x l_ba^b) - Omega_ie^e C_b^e l_ba^b``,
    i.e. ``v_eb^e + (d C_b^e / dt) l_ba^b`` with ``d C_b^e / dt = C_b^e Omega_ib^b -
    Omega_ie^e C_b^e`` (Groves eq. 2.56).

    Parameters
    ----------
    truth : Truth
    w_ib_b : ndarray, shape (N - 1, 3)
        True mean angular rate over each truth interval (:func:`ideal_imu`), body FLU, rad/s.
    lever_arm_b : array_like, shape (3,)
        IMU origin to antenna, body FLU, m.
    k : ndarray of int, shape (M,)
        Truth sample indices.

    Returns
    -------
    ndarray, shape (M, 3)
    """
    k = np.asarray(k, dtype=int)
    # The rate at sample k: the mean of the intervals ending and starting there.
    before = w_ib_b[np.clip(k - 1, 0, len(w_ib_b) - 1)]
    after = w_ib_b[np.clip(k, 0, len(w_ib_b) - 1)]
    w = 0.5 * (before + after)
    lever = np.asarray(lever_arm_b, dtype=float)
    C = truth.C_b_e[k]
    rot = np.einsum("nij,nj->ni", C, np.cross(w, lever))
    earth = np.cross(OMEGA_IE_E, C @ lever)
    return truth.v_e[k] + rot - earth


def simulate(scenario: Scenario, seed: int = 0) -> SimulatedRun:
    """Simulate truth, IMU and GNSS for a scenario.

    The truth depends only on the scenario; ``seed`` draws the sensor errors
    and the initial-solution error. The GNSS velocity noise (when
    ``scenario.gnss.velocity_sigma > 0``) comes from a stream of its own
    spawned from ``seed``, so the other draws are the same with or without it.

    Parameters
    ----------
    scenario : Scenario
    seed : int
        Seed of the random generator.

    Returns
    -------
    SimulatedRun
    """
    rng = np.random.default_rng(seed)
    truth = make_trajectory(scenario.profile)
    t_imu, f_ib_b, w_ib_b = ideal_imu(truth)
    # The IMU measures in its own frame, mounted at imu_mounting_rpy in the body frame.
    C_b_imu = euler_to_dcm(*scenario.imu_mounting_rpy).T
    imu = corrupt(t_imu, f_ib_b @ C_b_imu.T, w_ib_b @ C_b_imu.T, scenario.imu, rng)
    t_fix = fix_times(truth.t[0], truth.t[-1], scenario.gnss.rate_hz)
    k = np.clip(np.round(t_fix * scenario.profile.rate).astype(int), 0, len(truth.t) - 1)
    r_ant_e = truth.r_e[k] + (truth.C_b_e[k] @ np.asarray(scenario.lever_arm_b))
    v_ant_e = antenna_velocity(truth, w_ib_b, scenario.lever_arm_b, k)
    rng_velocity = None
    if scenario.gnss.velocity_sigma > 0.0:
        rng_velocity = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    gnss = simulate_gnss(truth.t[k], r_ant_e, scenario.gnss, rng, v_ant_e=v_ant_e, rng_velocity=rng_velocity)
    initial = perturb_initial(truth, imu.f_ib_b @ C_b_imu, f_ib_b, scenario.initial_error, rng)
    return SimulatedRun(scenario, truth, t_imu, imu, gnss, r_ant_e, initial, v_ant_e)


def preset_grade(model: ImuErrorModel) -> str | None:
    """The ``imu.grade`` preset an error model is, or None for a custom model."""
    plain = replace(model, bias_instability=False)  # (the simulator's extra; the filter's preset is the same)
    return next((g for g in GRADES if ImuErrorModel.preset(g) == plain), None)


def _first_fix_deg(run: SimulatedRun) -> list[float]:
    """``[lat_deg, lon_deg, alt_m]`` of the first valid simulated fix (the start point if none is)."""
    g, tr = run.gnss, run.truth
    valid = np.flatnonzero(g.valid)
    if not len(valid):
        return [float(np.degrees(tr.lat[0])), float(np.degrees(tr.lon[0])), float(tr.alt[0])]
    k = int(valid[0])
    return [float(np.degrees(g.lat[k])), float(np.degrees(g.lon[k])), float(g.alt[k])]


def matching_parameters(run: SimulatedRun) -> dict[str, Any]:
    """The fusion parameters that describe a simulated run's sensors and start.

    IMU grade, mounting, lever arm, GNSS error model, the initial heading (deg,
    clockwise from North), the datum of ``/ground_truth/odom``'s ``map`` frame
    (the first valid fix, as ``datum: []`` gives it),
    and a levelling window that ends before the first manoeuvre (the vessel is
    still at its mooring then). With GNSS velocities (``gnss.velocity_sigma > 0``)
    also ``gnss_velocity_topic`` (``/gps/vel``, as ``insgps simulate`` writes it),
    its type and ``gnss.velocity_sigma``.
    """
    sc, tr = run.scenario, run.truth
    g = sc.gnss
    params: dict[str, Any] = {
        "gnss.lever_arm": [float(x) for x in sc.lever_arm_b],
        "gnss.correlated_sigma_h": float(g.correlated_sigma_h),
        "gnss.correlated_sigma_v": float(g.correlated_sigma_v),
        "gnss.correlation_time": float(g.correlation_time),
        "initial_heading": float((90.0 - np.degrees(float(tr.rpy[0, 2]))) % 360.0),
        "datum": _first_fix_deg(run),
        "imu.mounting_rpy": [float(np.degrees(a)) for a in sc.imu_mounting_rpy],
        "init.levelling_time": float(min(5.0, min((p.start for p in sc.profile.pulses), default=5.0))),
    }
    if g.velocity_sigma > 0.0:
        params["gnss_velocity_topic"] = GNSS_VELOCITY_TOPIC
        params["gnss_velocity_type"] = "twist_with_covariance"
        params["gnss.velocity_sigma"] = float(g.velocity_sigma)
    grade = preset_grade(sc.imu)
    if grade is not None:
        params["imu.grade"] = grade
    return params
