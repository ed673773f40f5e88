"""Outages cut into real recordings (issue 23): ``make eval-real``.

A recording has no truth, but its own fixes can be one: the fixes of a window
are withheld from the replay (an outage cut in), the replay bridges the window,
and its output is compared with the withheld fixes. Two baselines bridge the
same window from the same fixes, so a figure says whether the INS earns its
place:

``hold``
    the last fix before the outage, held;
``const_velocity``
    a least-squares straight line through the fixes of the last
    :data:`CV_WINDOW` s before the outage, extrapolated at constant velocity.

Every recording is replayed as a user replays it (``insgps replay BAG --params
FILE``: :func:`insgps_ros.replay.replay_bag` on a copy of the bag without the
withheld fixes), with 30 s and 60 s outages starting every :data:`STEP` s from
:data:`FIRST` s after the bag's start. Per outage: the horizontal error at the
end of the outage and its maximum (m), for the filter and both baselines; the
horizontal NEES inside the outage (the fused covariance of ``/gps/filtered``
plus the withheld fix's own, so the reference's noise is not counted against
the filter); and the misleading seconds (Mahalanobis ``d^2 > 25`` with the same
covariance: wrong and confident).

Usage::

    python bench/eval_real.py                       # every recording of RECORDINGS found
    python bench/eval_real.py BAG:PARAMS [...]      # your own (PARAMS: a ROS 2 parameter file)
    python bench/eval_real.py --durations 30 --json bench/eval_real.json --plot docs/
    python bench/eval_real.py --set constraints.nonholonomic=false   # the same without the constraint
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from insgps_ros.bag import BagReader, BagWriter
from insgps_ros.graph.cdr import fix_from_cdr
from insgps_ros.graph.inputs import fix_problem
from insgps_ros.graph.params import FUSION, load_params
from insgps_ros.nav.earth import C_e_n, geodetic_to_ecef
from insgps_ros.replay import replay_bag

ROOT = Path(__file__).resolve().parents[1]

#: Recordings of ``../shared/data`` and the parameter file each is replayed with.
RECORDINGS: dict[str, str] = {"husky_gps_imu": "config/husky.yaml"}
DATA_DIR = ROOT.parent / "shared" / "data"
#: Outage lengths, s.
DURATIONS = (30.0, 60.0)
#: First outage start after the bag's first message, and the step between starts, s.
FIRST, STEP = 100.0, 50.0
#: Fixes before the outage that the constant-velocity baseline fits, s.
CV_WINDOW = 2.0
#: Mahalanobis d^2 beyond which an output is misleading (5 sigma, 2 dof).
MISLEADING_D2 = 25.0


@dataclass
class Fixes:
    """The valid fixes of a recording in its map frame (ENU at the first valid fix)."""

    t: NDArray  # stamps, s
    enu: NDArray  # (N, 3) antenna position, m
    cov: NDArray  # (N, 3, 3) ENU covariance, m^2


@dataclass
class OutageResult:
    """One outage cut into one recording: the filter's and the baselines' horizontal errors (m)."""

    recording: str
    start: float  # s after the bag's start
    duration: float  # s
    end_h: float
    max_h: float
    hold_end_h: float
    hold_max_h: float
    cv_end_h: float
    cv_max_h: float
    nees_h: float  # mean over the withheld fixes
    misleading_s: float
    fixes: int  # withheld fixes compared
    t: list[float]  # per withheld fix: s into the outage
    err_h: list[float]  # filter
    sigma_h: list[float]  # the filter's own horizontal 1-sigma (sqrt of the larger eigenvalue)
    cv_err_h: list[float]


def enu_frame(lat: float, lon: float, alt: float) -> tuple[NDArray, NDArray]:
    """ECEF origin (m) and ECEF -> ENU rotation of a map frame at a geodetic point (rad, m)."""
    return geodetic_to_ecef(lat, lon, alt), C_e_n(lat, lon)


def read_fixes(
    bag: str | Path, topic: str, frame: tuple[NDArray, NDArray] | None = None
) -> tuple[Fixes, tuple[NDArray, NDArray]]:
    """The usable fixes of ``topic`` (status and covariance screened as the fusion does), in ENU.

    ``frame`` defaults to the ENU frame at the first usable fix; it is returned too.
    """
    rows = []
    with BagReader(bag) as r:
        for _, _, data in r.raw_messages([topic]):
            f = fix_from_cdr(data)
            if fix_problem(f) is None:
                rows.append(f)
    if not rows:
        raise SystemExit(f"eval_real: no usable fix on {topic} in {bag}")
    if frame is None:
        frame = enu_frame(rows[0].lat_rad, rows[0].lon_rad, rows[0].alt_m)
    r0, C = frame
    r_e = np.array([geodetic_to_ecef(f.lat_rad, f.lon_rad, f.alt_m) for f in rows])
    return Fixes(np.array([f.t for f in rows]), (r_e - r0) @ C.T, np.array([f.cov_enu for f in rows])), frame


def cut_bag(src: str | Path, dst: str | Path, topic: str, start: float, end: float) -> int:
    """Copy ``src`` to ``dst`` without the messages of ``topic`` stamped in ``[start, end)``; how many."""
    dropped = 0
    with BagReader(src) as r, BagWriter(dst, overwrite=True) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor")
        for name, stamp_ns, data in r.raw_messages():
            if name == topic and start <= fix_from_cdr(data).t < end:
                dropped += 1
                continue
            w.write_cdr(name, data, stamp_ns)
    return dropped


def baselines(fixes: Fixes, t0: float, t: NDArray) -> tuple[NDArray, NDArray]:
    """Horizontal positions (m) at ``t`` of the hold and constant-velocity baselines (fixes before ``t0``)."""
    before = fixes.t < t0
    tb, pb = fixes.t[before], fixes.enu[before, :2]
    hold = np.repeat(pb[-1][None], len(t), axis=0)
    sel = tb >= tb[-1] - CV_WINDOW
    if sel.sum() < 2:
        return hold, hold
    A = np.c_[np.ones(sel.sum()), tb[sel] - tb[-1]]
    (p_last, v), *_ = np.linalg.lstsq(A, pb[sel], rcond=None)
    return hold, p_last + np.outer(t - tb[-1], v)


def with_overrides(params: str, overrides: dict[str, object], path: Path) -> Path:
    """A parameter file at ``path``: the values of ``params`` for the fusion, then ``overrides``."""
    values = {**load_params(params, FUSION), **overrides}
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}))
    return path


def evaluate(
    recording: str, bag: str, params: str, start: float, duration: float, overrides: dict | None = None
) -> OutageResult:
    """Cut one outage into ``bag``, replay it with ``params`` (and ``overrides``), compare with the fixes."""
    values = load_params(params, FUSION)
    topic = str(values["gnss_topic"])
    with BagReader(bag) as r:
        t_bag = r.start_ns * 1e-9
    fixes, frame = read_fixes(bag, topic)
    a, b = t_bag + start, t_bag + start + duration
    work = Path(tempfile.mkdtemp(prefix="insgps_eval_real_"))
    try:
        if overrides:
            params = str(with_overrides(params, overrides, work / "params.yaml"))
        cut_bag(bag, work / "in", topic, a, b)
        replay_bag(work / "in", work / "out", params)
        fused, _ = read_fixes(work / "out", "/gps/filtered", frame)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    inside = (fixes.t >= a) & (fixes.t < b)
    t, ref, R = fixes.t[inside], fixes.enu[inside, :2], fixes.cov[inside, :2, :2]
    # The fused output at each withheld fix's stamp (the newest at or before it).
    k = np.searchsorted(fused.t, t, side="right") - 1
    p, P = fused.enu[k, :2], fused.cov[k, :2, :2]
    e = p - ref
    err = np.hypot(e[:, 0], e[:, 1])
    S = P + R
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(S, e[..., None])[..., 0])
    interval = float(np.median(np.diff(fixes.t)))
    hold, cv = baselines(fixes, a, t)
    hold_e = np.hypot(*(hold - ref).T)
    cv_e = np.hypot(*(cv - ref).T)
    sigma = np.sqrt(np.linalg.eigvalsh(P)[:, -1])
    return OutageResult(
        recording,
        start,
        duration,
        float(err[-1]),
        float(err.max()),
        float(hold_e[-1]),
        float(hold_e.max()),
        float(cv_e[-1]),
        float(cv_e.max()),
        float(d2.mean() / 2.0),
        float((d2 > MISLEADING_D2).sum() * interval),
        int(inside.sum()),
        (t - a).tolist(),
        err.tolist(),
        sigma.tolist(),
        cv_e.tolist(),
    )


def recordings(specs: list[str]) -> list[tuple[str, str, str]]:
    """``(name, bag, params)`` of the ``BAG:PARAMS`` specs, or of :data:`RECORDINGS` found in ``DATA_DIR``."""
    out = []
    if specs:
        for spec in specs:
            bag, sep, params = spec.rpartition(":")
            if not sep or not bag:
                raise SystemExit(f"eval_real: give BAG:PARAMS, got {spec!r}")
            out.append((Path(bag).name, bag, params))
        return out
    for name, params in RECORDINGS.items():
        bag = DATA_DIR / name
        if bag.exists():
            out.append((name, str(bag), str(ROOT / params)))
        else:
            print(f"eval_real: {bag} not found: skipped", file=sys.stderr)
    return out


def table(results: list[OutageResult]) -> str:
    """Markdown table: one row per outage, and per recording and duration the worst and mean."""
    lines = [
        "| recording | outage (s) | end / max: insgps_ros (m) | hold (m) | constant velocity (m) | "
        "NEES_h in the outage | misleading s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        win = "**" if r.max_h <= r.cv_max_h else ""
        lines.append(
            f"| {r.recording} | {r.start:g}-{r.start + r.duration:g} | "
            f"{win}{r.end_h:.1f} / {r.max_h:.1f}{win} | "
            f"{r.hold_end_h:.1f} / {r.hold_max_h:.1f} | {r.cv_end_h:.1f} / {r.cv_max_h:.1f} | "
            f"{r.nees_h:.2f} | {r.misleading_s:.1f} |"
        )
    return "\n".join(lines)


def plot(results: list[OutageResult], path: Path) -> None:
    """Horizontal error through each outage with the filter's 3-sigma and the constant-velocity baseline."""
    from insgps_ros.report.style import new_figure, save_figure

    groups = sorted({(r.recording, r.duration) for r in results})
    fig = new_figure(6.0 * len(groups), 4.0)
    for i, (rec, dur) in enumerate(groups):
        ax = fig.add_subplot(1, len(groups), i + 1)
        rows = [x for x in results if (x.recording, x.duration) == (rec, dur)]
        top = 1.3 * max(max(max(r.err_h), max(r.cv_err_h)) for r in rows)
        ax.set_ylim(0.0, top)  # (the 3 sigma lines may leave the axes: the errors are what is compared)
        for j, r in enumerate(rows):
            c = f"C{j}"
            ax.plot(r.t, r.err_h, color=c, lw=1.4, label=f"from {r.start:g} s")
            ax.plot(r.t, 3.0 * np.asarray(r.sigma_h), color=c, lw=0.8, ls=":")
            ax.plot(r.t, r.cv_err_h, color=c, lw=0.8, ls="--")
        ax.set_title(
            f"{rec}: {dur:g} s outages (solid: insgps_ros, dotted: its 3 sigma, dashed: const. velocity)",
            fontsize=8,
        )
        ax.set_xlabel("time into the outage (s)")
        ax.set_ylabel("horizontal error against the withheld fixes (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path)


def _rounded(x: object) -> object:
    """Floats to 4 decimals (mm, ms), through lists and dicts: a JSON file of a reasonable size."""
    if isinstance(x, float):
        return round(x, 4)
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def _job(args: tuple[str, str, str, float, float, dict]) -> OutageResult:
    return evaluate(*args)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "recordings", nargs="*", metavar="BAG:PARAMS", help="default: RECORDINGS in ../shared/data"
    )
    ap.add_argument("--durations", type=float, nargs="+", default=list(DURATIONS))
    ap.add_argument("--first", type=float, default=FIRST, help="first outage start after the bag's start, s")
    ap.add_argument("--step", type=float, default=STEP, help="between outage starts, s")
    ap.add_argument("-j", "--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter of every recording (YAML value), e.g. constraints.nonholonomic=false",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--plot", type=Path, default=None, help="write eval_real_<recording>.png into this dir")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"eval_real: --set takes KEY=VALUE, got {item!r}")
        overrides[key] = yaml.safe_load(value)
    jobs = []
    for name, bag, params in recordings(args.recordings):
        with BagReader(bag) as r:
            length = (r.end_ns - r.start_ns) * 1e-9
        for duration in args.durations:
            start = args.first
            while start + duration <= length - 1.0:
                jobs.append((name, bag, params, start, duration, overrides))
                start += args.step
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(_job, jobs))
    print(table(results))
    if args.json is not None:
        args.json.write_text(json.dumps([_rounded(asdict(r)) for r in results], indent=1) + "\n")
    if args.plot is not None:
        args.plot.mkdir(parents=True, exist_ok=True)
        for rec in sorted({r.recording for r in results}):
            plot([r for r in results if r.recording == rec], args.plot / f"eval_real_{rec}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
