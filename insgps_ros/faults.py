"""Crafted sensor faults on recorded bags, and how well the fused solution comes back from them.

Used by the fault tests (``test/test_faults.py``) and the fault evaluation
(``bench/faults.py``, ``make faults``). A fault is an *edit* of a bag's message
stream (``(topic, log_ns, msg)`` in log-time order):

* :func:`drop_imu`: IMU samples lost over an interval (a driver or queue dropout);
* :func:`freeze_fixes`: the receiver repeats its last position with fresh stamps;
* :func:`offset_fixes`: the fixes are offset (a multipath trap, a datum switch);
* :func:`invalid_fixes`: every fix carries another status (``STATUS_UNKNOWN`` ...).

:data:`TURN_WAVES` and :data:`STRAIGHT_5` are the scenarios the faults are crafted on.

:func:`recovery` measures an output bag against its ``/ground_truth/odom``:
horizontal error, whether it lies inside the published 3-sigma ellipse, and the
re-initialisations counted on ``/diagnostics``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from insgps_ros.bag import BagReader, BagWriter, msg_types
from insgps_ros.graph.msgs import diagnostics_from_msg, fix_from_msg, fix_to_msg, odom_from_msg

Message = tuple[str, int, Any]
Edit = Callable[[Iterator[Message]], Iterator[Message]]

#: chi-square(2) point of the 3-sigma (99.73 %) ellipse, ``-2 ln(1 - 0.9973)``.
CHI2_2DOF_3SIGMA = -2.0 * math.log(1.0 - 0.9973)


#: A turn in waves (harbour_patrol's sea and receiver): under way at 4.25 m/s from 25 s,
#: a 5 deg/s turn from 60 s to 110 s.
TURN_WAVES = {
    "base": "harbour_patrol",
    "name": "turn_waves",
    "duration": 160.0,
    "pulses": [
        {"start": 5.0, "end": 25.0, "surge_accel": 0.25, "ramp": 3.0},
        {"start": 60.0, "end": 110.0, "yaw_rate": 5.0, "ramp": 3.0},
    ],
    "gnss": {"outages": [], "no_fix_probability": 0.0},
}
#: Straight at 5 m/s from the start, a gentle turn later.
STRAIGHT_5 = {
    "base": "harbour_patrol",
    "name": "straight_5",
    "duration": 140.0,
    "start": {"speed": 5.0},
    "pulses": [{"start": 110.0, "end": 130.0, "yaw_rate": 3.0, "ramp": 3.0}],
    "gnss": {"outages": [], "no_fix_probability": 0.0},
}


def rewrite(src: str | Path, dst: str | Path, edit: Edit, sensor_topics: tuple[str, ...] = ()) -> Path:
    """Copy bag ``src`` to ``dst`` through ``edit`` (message stream in, message stream out).

    Topics keep their types; ``sensor_topics`` (default: the IMU and NavSatFix
    topics) are recorded with sensor-data QoS, the others reliable.
    """
    dst = Path(dst)
    with BagReader(src) as r, BagWriter(dst) as w:
        topics = r.topics()
        sensors = sensor_topics or tuple(
            n for n, t in topics.items() if t in ("sensor_msgs/msg/Imu", "sensor_msgs/msg/NavSatFix")
        )
        for name, msgtype in topics.items():
            w.add_topic(name, msgtype, "sensor" if name in sensors else "reliable")
        for topic, ns, msg in edit(r.messages()):
            w.write(topic, msg, ns)
    return dst


def drop_imu(start: float, duration: float, topic: str = "/imu/data") -> Edit:
    """Lose the IMU samples logged in ``[start, start + duration)`` (s of log time)."""

    def edit(stream: Iterator[Message]) -> Iterator[Message]:
        for m in stream:
            if m[0] == topic and start <= m[1] * 1e-9 < start + duration:
                continue
            yield m

    return edit


def freeze_fixes(start: float, end: float, topic: str = "/gps/fix") -> Edit:
    """From ``start`` to ``end`` (s) every fix repeats the last one before ``start``, with its own stamp."""

    def edit(stream: Iterator[Message]) -> Iterator[Message]:
        types = msg_types()
        frozen = None
        for t_, ns, msg in stream:
            if t_ == topic:
                f = fix_from_msg(msg)
                if ns * 1e-9 < start:
                    frozen = f
                elif ns * 1e-9 < end and frozen is not None:
                    g = fix_from_msg(msg)
                    g.lat_rad, g.lon_rad, g.alt_m = frozen.lat_rad, frozen.lon_rad, frozen.alt_m
                    g.cov_enu = frozen.cov_enu
                    msg = fix_to_msg(types, g)
            yield t_, ns, msg

    return edit


def offset_fixes(start: float, end: float, east_m: float, topic: str = "/gps/fix") -> Edit:
    """Shift the fixes logged in ``[start, end)`` (s) by ``east_m`` metres to the East."""

    def edit(stream: Iterator[Message]) -> Iterator[Message]:
        types = msg_types()
        for t_, ns, msg in stream:
            if t_ == topic and start <= ns * 1e-9 < end:
                f = fix_from_msg(msg)
                if math.isfinite(f.lat_rad):
                    f.lon_rad += east_m / (6378137.0 * math.cos(f.lat_rad))
                    msg = fix_to_msg(types, f)
            yield t_, ns, msg

    return edit


def invalid_fixes(status: int, topic: str = "/gps/fix") -> Edit:
    """Every fix with status ``status`` (e.g. ``STATUS_UNKNOWN``, Jazzy's default)."""

    def edit(stream: Iterator[Message]) -> Iterator[Message]:
        types = msg_types()
        for t_, ns, msg in stream:
            if t_ == topic:
                f = fix_from_msg(msg)
                f.status = status
                msg = fix_to_msg(types, f)
            yield t_, ns, msg

    return edit


def read_topic(bag: str | Path, topic: str) -> list:
    """Every message of ``topic``."""
    with BagReader(bag) as r:
        if topic not in r.topics():
            return []
        return [m for _, _, m in r.messages([topic])]


def last_diagnostics(bag: str | Path) -> dict[str, str]:
    """The values of the last ``/diagnostics`` status of an output bag."""
    msgs = read_topic(bag, "/diagnostics")
    if not msgs:
        return {}
    _, statuses = diagnostics_from_msg(msgs[-1])
    return statuses[0].values


def fused_errors(out: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps (s), horizontal ENU errors (N, 2) (m) and horizontal covariances (N, 2, 2) (m^2)
    of ``/odometry/filtered`` against ``/ground_truth/odom`` (same stamps)."""
    truth = {round(o.t, 6): o.position for o in map(odom_from_msg, read_topic(out, "/ground_truth/odom"))}
    t, e, P = [], [], []
    for m in read_topic(out, "/odometry/filtered"):
        o = odom_from_msg(m)
        ref = truth.get(round(o.t, 6))
        if ref is None:
            continue
        t.append(o.t)
        e.append((o.position - ref)[:2])
        P.append(np.asarray(m.pose.covariance, float).reshape(6, 6)[:2, :2])
    return np.array(t), np.array(e).reshape(-1, 2), np.array(P).reshape(-1, 2, 2)


def recovery(
    out: str | Path,
    fault: tuple[float, float],
    reference: str | Path | None = None,
    settle: float = 30.0,
    window: float = 10.0,
) -> dict[str, float]:
    """How the fused solution of ``out`` came back from a fault over ``fault = (start, end)`` (s).

    Parameters
    ----------
    out : path
        Output bag of the replay with the fault.
    fault : (float, float)
        Start and end of the fault, s.
    reference : path, optional
        Output bag of the same run without the fault.
    settle, window : float
        The solution is judged over ``[end + settle, end + settle + window]``, s.

    Returns
    -------
    dict
        ``max_during``: largest horizontal error during the fault, m;
        ``h_back``: RMS horizontal error over the judging window, m;
        ``nees_back``: largest horizontal NEES there (inside the published 3-sigma
        ellipse: below :data:`CHI2_2DOF_3SIGMA`, 11.8); ``inside_back``: the share of
        its epochs inside that ellipse;
        ``d_back``: largest horizontal distance from the fault-free run there, m
        (NaN without ``reference``); ``inside_3sigma_after``: fraction of the epochs
        from ``end + settle`` on inside the 3-sigma ellipse; ``max_after``: largest
        error from ``end + settle`` on, m; ``reinitialisations`` (``/diagnostics``);
        ``rms``: whole run, m.
    """
    t, e, P = fused_errors(out)
    h = np.hypot(e[:, 0], e[:, 1])
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(P), e)
    a, b = fault
    during = (t >= a) & (t <= b)
    back = (t >= b + settle) & (t <= b + settle + window)
    after = t >= b + settle
    d = last_diagnostics(out)
    d_back = math.nan
    if reference is not None:
        tr, er, _ = fused_errors(reference)
        ref = {round(x, 6): y for x, y in zip(tr, er, strict=True)}
        dist = [
            math.hypot(*(e[i] - ref[round(t[i], 6)])) for i in np.nonzero(back)[0] if round(t[i], 6) in ref
        ]
        d_back = max(dist) if dist else math.nan

    def peak(x: np.ndarray, sel: np.ndarray) -> float:
        return float(x[sel].max()) if sel.any() else math.nan

    return {
        "max_during": peak(h, during),
        "h_back": float(np.sqrt(np.mean(h[back] ** 2))) if back.any() else math.nan,
        "nees_back": peak(nees, back),
        "inside_back": float(np.mean(nees[back] <= CHI2_2DOF_3SIGMA)) if back.any() else math.nan,
        "d_back": d_back,
        "inside_3sigma_after": float(np.mean(nees[after] <= CHI2_2DOF_3SIGMA)) if after.any() else math.nan,
        "max_after": peak(h, after),
        "reinitialisations": float(d.get("position_reinitialisations", "nan")),
        "rms": float(np.sqrt(np.mean(h**2))) if len(h) else math.nan,
    }


def alignment_scenario(
    grade: str, speed: float, start_at: float = 10.0, duration: float = 80.0
) -> dict[str, Any]:
    """A vessel moored until ``start_at`` (s), then under way at ``speed`` (m/s), a 90 deg turn later.

    1 m fixes at 1 Hz, small waves, a 1 m antenna pole; ``start_at = 0`` is under way from the
    first sample. The scenario of the alignment tests and of ``bench/alignment.py``.
    """
    pulses: list[dict[str, float]] = []
    start = {"lat": 59.9, "lon": 10.7, "heading": 200.0, "speed": 0.0}
    if speed > 0.0 and start_at > 0.0:
        pulses.append({"start": start_at, "end": start_at + 4.0, "surge_accel": speed / 3.0, "ramp": 1.0})
    elif speed > 0.0:
        start["speed"] = speed
    if speed > 0.0 and duration > start_at + 40.0:
        pulses.append({"start": start_at + 30.0, "end": start_at + 60.0, "yaw_rate": 3.0, "ramp": 3.0})
    return {
        "name": f"align_{grade}_{speed:g}",
        "duration": duration,
        "imu_rate": 50.0,
        "start": start,
        "pulses": pulses,
        "waves": [{"period": 5.0, "roll": 2.0, "pitch": 1.0, "heave": 0.15}],
        "lever_arm": [0.0, 0.0, 1.0],
        "imu": {"grade": grade},
        "gnss": {"rate_hz": 1.0, "sigma_h": 1.0, "sigma_v": 2.0},
        "initial_error": {"levelling_time": 5.0},
    }


def first_fused_heading(out: str | Path) -> tuple[float, float, float] | None:
    """Stamp of the first fused message, its heading error against the truth and its 1-sigma (deg)."""
    from insgps_ros.nav.rotation import dcm_to_euler, quat_to_dcm

    fused = read_topic(out, "/odometry/filtered")
    if not fused:
        return None
    o = odom_from_msg(fused[0])
    truth = {round(x.t, 6): x for x in map(odom_from_msg, read_topic(out, "/ground_truth/odom"))}
    g = truth[round(o.t, 6)]
    err = dcm_to_euler(quat_to_dcm(o.orientation_xyzw) @ quat_to_dcm(g.orientation_xyzw).T)[2]
    sigma = math.sqrt(np.asarray(fused[0].pose.covariance).reshape(6, 6)[5, 5])
    return o.t, math.degrees(float(err)), math.degrees(sigma)
