"""Writing the smoothed solution into the output bag: ``/odometry/smoothed`` and ``/gps/smoothed``.

:func:`smooth_into_bag` runs the backward pass over the store's epochs, reads
the input bag's IMU topic again (screened and mounted as the forward filter
took it, a restart where it looped), runs the IMU-rate pass over it and writes
the smoothed states to :data:`SMOOTHED_TOPICS` with the forward topics' types,
frames and covariance layout (:class:`~insgps_ros.graph.blocks.Encoder`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from insgps_ros.graph.ins import STAMP_TOLERANCE
from insgps_ros.graph.types import MSGTYPE_NAVSATFIX, MSGTYPE_ODOMETRY, ImuSample
from insgps_ros.nav.loosely_coupled import FilterConfig
from insgps_ros.smoother.imu_pass import SmoothedState, smoothed_states
from insgps_ros.smoother.rts import rts_backward
from insgps_ros.smoother.store import EpochStore

if TYPE_CHECKING:
    from insgps_ros.bag import BagWriter
    from insgps_ros.graph.frames import MapFrame

__all__ = ["SMOOTHED_TOPICS", "smooth_into_bag"]

#: Output topics of the smoother: name -> (type, offered QoS), as the forward ones.
SMOOTHED_TOPICS: dict[str, tuple[str, str]] = {
    "/odometry/smoothed": (MSGTYPE_ODOMETRY, "reliable"),
    "/gps/smoothed": (MSGTYPE_NAVSATFIX, "reliable"),
}
_TOL = STAMP_TOLERANCE

#: Smoothed states encoded and written at once (templates over arrays: :mod:`insgps_ros.graph.blocks`).
_WRITE = 2000


def _median_interval(times: Iterable[float]) -> float:
    t = np.array(list(times))
    return float(np.median(np.diff(t))) if len(t) >= 2 else 0.01


def smooth_into_bag(
    writer: BagWriter,
    bag: str | Path,
    store: EpochStore,
    config: FilterConfig,
    map_frame: MapFrame,
    values: Mapping[str, Any],
    progress: Callable[[float], None] | None = None,
) -> int:
    """Backward pass, then the IMU-rate pass over ``bag``'s IMU topic, written to ``writer``.

    Parameters
    ----------
    writer : BagWriter
        The open output bag, with :data:`SMOOTHED_TOPICS` added.
    bag : str or Path
        The input bag (its IMU samples are read again).
    store : EpochStore
        The forward pass's epochs.
    config : FilterConfig
        The forward filter's configuration (``FusionComponent.config``).
    map_frame : MapFrame
        The ``map`` frame of ``/odometry/filtered`` (``FusionComponent.map``).
    values : mapping
        The fusion's parameters: ``imu_topic``, frames, IMU screening and mounting.
    progress : callable, optional
        Called with the fraction of IMU samples done.

    Returns
    -------
    int
        Smoothed states written (0 if the filter never aligned).
    """
    from insgps_ros.bag import BagReader
    from insgps_ros.graph.blocks import Encoder, imu_samples_from_cdr
    from insgps_ros.graph.inputs import LOOP, OK, ImuGate, Mounting
    from insgps_ros.graph.outputs import FusedRun
    from insgps_ros.graph.types import SERVICE_GPS

    if len(store) == 0:
        return 0
    records = store.records()
    smoothed = rts_backward(records, store.allocate_smoothed())
    imu_topic = str(values["imu_topic"])
    base, frame = str(values["base_frame"]), str(values["map_frame"])
    gate = ImuGate(float(values["imu.loop_threshold"]), float(values["imu.gap_warning"]))
    mounting = Mounting.from_rpy_deg(values["imu.mounting_rpy"])
    rotate = None if mounting.identity else mounting.apply  # (checked once, not per sample)
    t_first = float(records[0]["t"])
    recent: deque[float] = deque(maxlen=20)  # the forward filter's IMU interval: at its alignment
    density = config.noise.gyroscope_noise_density
    encoder = Encoder()
    out: list[SmoothedState] = []  # (encoded and written a block at a time)
    gyro_sigma = math.nan

    def write() -> None:
        t = [st.t for st in out]
        r, v, C = (np.array([getattr(st.nav, k) for st in out]) for k in ("r_e", "v_e", "C_b_e"))
        run = FusedRun(
            t, r, v, C, np.array([st.w_ib_b for st in out]), [st.P for st in out], np.arange(len(out)),
            gyro_sigma, map_frame, SERVICE_GPS, base, frame,
        )  # fmt: skip
        for ns, odom, fix in encoder.fused([run]):
            writer.write_block("/odometry/smoothed", ns, odom)  # (odom_to_cdr of map_frame.odom's bytes)
            writer.write_block("/gps/smoothed", ns, fix)  # (of nav_to_fix's)
        out.clear()

    written = 0
    with BagReader(bag) as reader:
        total = max(reader.message_count(imu_topic), 1)

        def samples() -> Iterator[ImuSample | None]:
            done = 0
            for block in reader.record_blocks([imu_topic]):
                for s in imu_samples_from_cdr([block.record(i) for i in range(len(block))]):
                    verdict = gate.check(s)
                    if verdict == LOOP:  # the forward filter restarts and takes this sample as its first
                        yield None
                        verdict = OK
                    if verdict == OK:
                        if s.t <= t_first + _TOL:
                            recent.append(s.t)
                        yield s if rotate is None else rotate(s)
                done += len(block)
                if progress is not None:
                    progress(done / total)

        try:
            for st in smoothed_states(records, smoothed, config, samples()):
                if math.isnan(gyro_sigma):
                    gyro_sigma = density / math.sqrt(_median_interval(recent))
                out.append(st)
                written += 1
                if len(out) >= _WRITE:
                    write()
        finally:  # (an interrupted pass keeps what it has smoothed)
            if out:
                write()
    return written
