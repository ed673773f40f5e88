"""ROS-free logic of ``imu_sim_node``: a scenario's IMU samples and truth, released by time.

The whole run is simulated once (:func:`insgps_ros.sim.scenario.simulate`,
deterministic for a seed); :meth:`ImuSimComponent.until` hands out the samples
whose stamp has come. Stamps are ``t0`` plus the scenario time.
"""

from __future__ import annotations

import numpy as np

from insgps_ros.graph.frames import MapFrame
from insgps_ros.graph.types import ImuSample, Odom
from insgps_ros.nav.strapdown import NavState
from insgps_ros.sim.scenario import SimulatedRun

#: Frame of /imu/data (REP-145).
IMU_FRAME = "imu_link"
_ZERO9 = np.zeros((9, 9))


def truth_map_frame(run: SimulatedRun, datum: list[float] | None = None) -> MapFrame:
    """The ``map`` frame of ``/ground_truth/odom``: the fusion's, by the same rule.

    ``datum`` (``[lat_deg, lon_deg, alt_m]``) if given, else the first valid
    simulated fix, which a ``fusion_node`` with ``datum: []`` takes as its
    map origin: truth and fused output share one frame either way.
    """
    if datum:
        return MapFrame.at_deg(datum)
    g = run.gnss
    k = int(np.flatnonzero(g.valid)[0]) if np.any(g.valid) else None
    if k is None:  # no fix at all: the start point
        tr = run.truth
        return MapFrame.at(float(tr.lat[0]), float(tr.lon[0]), float(tr.alt[0]))
    return MapFrame.at(float(g.lat[k]), float(g.lon[k]), float(g.alt[k]))


class ImuSimComponent:
    """Publishes a simulated run's IMU samples and truth.

    Parameters
    ----------
    run : SimulatedRun
    t0 : float
        Stamp of scenario time zero, s.
    datum : list of float, optional
        The ``datum`` parameter (:func:`truth_map_frame`).
    """

    def __init__(self, run: SimulatedRun, t0: float = 0.0, datum: list[float] | None = None) -> None:
        self.run = run
        self.t0 = t0
        self.map = truth_map_frame(run, datum)
        self._k = 0

    @property
    def done(self) -> bool:
        """True when every sample has been released."""
        return self._k >= len(self.run.t_imu)

    def until(self, t: float) -> list[tuple[ImuSample, Odom]]:
        """Samples (with the truth at their stamp) stamped up to ``t`` and not yet released."""
        out = []
        run, truth = self.run, self.run.truth
        while self._k < len(run.t_imu) and self.t0 + run.t_imu[self._k] <= t:
            k = self._k
            stamp = self.t0 + float(run.t_imu[k])
            sample = ImuSample(stamp, run.imu.f_ib_b[k].copy(), run.imu.w_ib_b[k].copy(), None, IMU_FRAME)
            nav = NavState(stamp, truth.r_e[k + 1], truth.v_e[k + 1], truth.C_b_e[k + 1])
            w_true = run.imu.w_ib_b[k] - run.imu.b_g[k]
            out.append((sample, self.map.odom(nav, w_true, _ZERO9, 0.0, "base_link", "map")))
            self._k += 1
        return out
